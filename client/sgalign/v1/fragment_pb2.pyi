from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Box(_message.Message):
    __slots__ = ("center", "size", "yaw")
    CENTER_FIELD_NUMBER: _ClassVar[int]
    SIZE_FIELD_NUMBER: _ClassVar[int]
    YAW_FIELD_NUMBER: _ClassVar[int]
    center: _containers.RepeatedScalarFieldContainer[float]
    size: _containers.RepeatedScalarFieldContainer[float]
    yaw: float
    def __init__(self, center: _Optional[_Iterable[float]] = ..., size: _Optional[_Iterable[float]] = ..., yaw: _Optional[float] = ...) -> None: ...

class PointCloud(_message.Message):
    __slots__ = ("num_points", "xyz", "rgb")
    NUM_POINTS_FIELD_NUMBER: _ClassVar[int]
    XYZ_FIELD_NUMBER: _ClassVar[int]
    RGB_FIELD_NUMBER: _ClassVar[int]
    num_points: int
    xyz: bytes
    rgb: bytes
    def __init__(self, num_points: _Optional[int] = ..., xyz: _Optional[bytes] = ..., rgb: _Optional[bytes] = ...) -> None: ...

class Mesh(_message.Message):
    __slots__ = ("num_vertices", "vertices", "num_faces", "faces")
    NUM_VERTICES_FIELD_NUMBER: _ClassVar[int]
    VERTICES_FIELD_NUMBER: _ClassVar[int]
    NUM_FACES_FIELD_NUMBER: _ClassVar[int]
    FACES_FIELD_NUMBER: _ClassVar[int]
    num_vertices: int
    vertices: bytes
    num_faces: int
    faces: bytes
    def __init__(self, num_vertices: _Optional[int] = ..., vertices: _Optional[bytes] = ..., num_faces: _Optional[int] = ..., faces: _Optional[bytes] = ...) -> None: ...

class Node(_message.Message):
    __slots__ = ("id", "point_cloud", "mesh", "caption", "referrals", "box", "label", "attributes")
    class AttributesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    ID_FIELD_NUMBER: _ClassVar[int]
    POINT_CLOUD_FIELD_NUMBER: _ClassVar[int]
    MESH_FIELD_NUMBER: _ClassVar[int]
    CAPTION_FIELD_NUMBER: _ClassVar[int]
    REFERRALS_FIELD_NUMBER: _ClassVar[int]
    BOX_FIELD_NUMBER: _ClassVar[int]
    LABEL_FIELD_NUMBER: _ClassVar[int]
    ATTRIBUTES_FIELD_NUMBER: _ClassVar[int]
    id: str
    point_cloud: PointCloud
    mesh: Mesh
    caption: str
    referrals: _containers.RepeatedScalarFieldContainer[str]
    box: Box
    label: str
    attributes: _containers.ScalarMap[str, str]
    def __init__(self, id: _Optional[str] = ..., point_cloud: _Optional[_Union[PointCloud, _Mapping]] = ..., mesh: _Optional[_Union[Mesh, _Mapping]] = ..., caption: _Optional[str] = ..., referrals: _Optional[_Iterable[str]] = ..., box: _Optional[_Union[Box, _Mapping]] = ..., label: _Optional[str] = ..., attributes: _Optional[_Mapping[str, str]] = ...) -> None: ...

class Edge(_message.Message):
    __slots__ = ("source", "target", "relation")
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    TARGET_FIELD_NUMBER: _ClassVar[int]
    RELATION_FIELD_NUMBER: _ClassVar[int]
    source: str
    target: str
    relation: str
    def __init__(self, source: _Optional[str] = ..., target: _Optional[str] = ..., relation: _Optional[str] = ...) -> None: ...

class Fragment(_message.Message):
    __slots__ = ("map_id", "session", "key", "frame", "timestamp", "attributes", "nodes", "edges")
    class AttributesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    KEY_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    ATTRIBUTES_FIELD_NUMBER: _ClassVar[int]
    NODES_FIELD_NUMBER: _ClassVar[int]
    EDGES_FIELD_NUMBER: _ClassVar[int]
    map_id: str
    session: str
    key: str
    frame: str
    timestamp: float
    attributes: _containers.ScalarMap[str, str]
    nodes: _containers.RepeatedCompositeFieldContainer[Node]
    edges: _containers.RepeatedCompositeFieldContainer[Edge]
    def __init__(self, map_id: _Optional[str] = ..., session: _Optional[str] = ..., key: _Optional[str] = ..., frame: _Optional[str] = ..., timestamp: _Optional[float] = ..., attributes: _Optional[_Mapping[str, str]] = ..., nodes: _Optional[_Iterable[_Union[Node, _Mapping]]] = ..., edges: _Optional[_Iterable[_Union[Edge, _Mapping]]] = ...) -> None: ...
