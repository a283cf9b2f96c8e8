from sgalign.v1 import fragment_pb2 as _fragment_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class FragmentInfo(_message.Message):
    __slots__ = ("fragment_id", "map_id", "session", "key", "content_hash", "num_nodes", "num_edges", "seq", "created_at", "model_version")
    FRAGMENT_ID_FIELD_NUMBER: _ClassVar[int]
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    KEY_FIELD_NUMBER: _ClassVar[int]
    CONTENT_HASH_FIELD_NUMBER: _ClassVar[int]
    NUM_NODES_FIELD_NUMBER: _ClassVar[int]
    NUM_EDGES_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    CREATED_AT_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    fragment_id: str
    map_id: str
    session: str
    key: str
    content_hash: str
    num_nodes: int
    num_edges: int
    seq: int
    created_at: float
    model_version: str
    def __init__(self, fragment_id: _Optional[str] = ..., map_id: _Optional[str] = ..., session: _Optional[str] = ..., key: _Optional[str] = ..., content_hash: _Optional[str] = ..., num_nodes: _Optional[int] = ..., num_edges: _Optional[int] = ..., seq: _Optional[int] = ..., created_at: _Optional[float] = ..., model_version: _Optional[str] = ...) -> None: ...

class Scope(_message.Message):
    __slots__ = ("map_id", "sessions", "fragment_ids")
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    SESSIONS_FIELD_NUMBER: _ClassVar[int]
    FRAGMENT_IDS_FIELD_NUMBER: _ClassVar[int]
    map_id: str
    sessions: _containers.RepeatedScalarFieldContainer[str]
    fragment_ids: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, map_id: _Optional[str] = ..., sessions: _Optional[_Iterable[str]] = ..., fragment_ids: _Optional[_Iterable[str]] = ...) -> None: ...

class FragmentQuery(_message.Message):
    __slots__ = ("fragment_id", "fragment")
    FRAGMENT_ID_FIELD_NUMBER: _ClassVar[int]
    FRAGMENT_FIELD_NUMBER: _ClassVar[int]
    fragment_id: str
    fragment: _fragment_pb2.Fragment
    def __init__(self, fragment_id: _Optional[str] = ..., fragment: _Optional[_Union[_fragment_pb2.Fragment, _Mapping]] = ...) -> None: ...

class Transform(_message.Message):
    __slots__ = ("matrix",)
    MATRIX_FIELD_NUMBER: _ClassVar[int]
    matrix: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, matrix: _Optional[_Iterable[float]] = ...) -> None: ...

class Registration(_message.Message):
    __slots__ = ("transform", "inliers", "rmse", "confidence")
    TRANSFORM_FIELD_NUMBER: _ClassVar[int]
    INLIERS_FIELD_NUMBER: _ClassVar[int]
    RMSE_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    transform: Transform
    inliers: int
    rmse: float
    confidence: float
    def __init__(self, transform: _Optional[_Union[Transform, _Mapping]] = ..., inliers: _Optional[int] = ..., rmse: _Optional[float] = ..., confidence: _Optional[float] = ...) -> None: ...

class UploadFragmentRequest(_message.Message):
    __slots__ = ("fragment",)
    FRAGMENT_FIELD_NUMBER: _ClassVar[int]
    fragment: _fragment_pb2.Fragment
    def __init__(self, fragment: _Optional[_Union[_fragment_pb2.Fragment, _Mapping]] = ...) -> None: ...

class UploadHeader(_message.Message):
    __slots__ = ("map_id", "session", "key", "total_bytes", "sha256")
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    KEY_FIELD_NUMBER: _ClassVar[int]
    TOTAL_BYTES_FIELD_NUMBER: _ClassVar[int]
    SHA256_FIELD_NUMBER: _ClassVar[int]
    map_id: str
    session: str
    key: str
    total_bytes: int
    sha256: str
    def __init__(self, map_id: _Optional[str] = ..., session: _Optional[str] = ..., key: _Optional[str] = ..., total_bytes: _Optional[int] = ..., sha256: _Optional[str] = ...) -> None: ...

class UploadFragmentChunk(_message.Message):
    __slots__ = ("header", "data")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    header: UploadHeader
    data: bytes
    def __init__(self, header: _Optional[_Union[UploadHeader, _Mapping]] = ..., data: _Optional[bytes] = ...) -> None: ...

class OverlapResult(_message.Message):
    __slots__ = ("fragment_id", "map_id", "session", "alignment_score", "mutual_matches", "overlaps", "registration")
    FRAGMENT_ID_FIELD_NUMBER: _ClassVar[int]
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    ALIGNMENT_SCORE_FIELD_NUMBER: _ClassVar[int]
    MUTUAL_MATCHES_FIELD_NUMBER: _ClassVar[int]
    OVERLAPS_FIELD_NUMBER: _ClassVar[int]
    REGISTRATION_FIELD_NUMBER: _ClassVar[int]
    fragment_id: str
    map_id: str
    session: str
    alignment_score: float
    mutual_matches: int
    overlaps: bool
    registration: Registration
    def __init__(self, fragment_id: _Optional[str] = ..., map_id: _Optional[str] = ..., session: _Optional[str] = ..., alignment_score: _Optional[float] = ..., mutual_matches: _Optional[int] = ..., overlaps: _Optional[bool] = ..., registration: _Optional[_Union[Registration, _Mapping]] = ...) -> None: ...

class UploadFragmentResponse(_message.Message):
    __slots__ = ("fragment", "node_ids", "node_keys", "created", "overlaps", "overlap_threshold", "pose")
    FRAGMENT_FIELD_NUMBER: _ClassVar[int]
    NODE_IDS_FIELD_NUMBER: _ClassVar[int]
    NODE_KEYS_FIELD_NUMBER: _ClassVar[int]
    CREATED_FIELD_NUMBER: _ClassVar[int]
    OVERLAPS_FIELD_NUMBER: _ClassVar[int]
    OVERLAP_THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    fragment: FragmentInfo
    node_ids: _containers.RepeatedScalarFieldContainer[int]
    node_keys: _containers.RepeatedScalarFieldContainer[str]
    created: bool
    overlaps: _containers.RepeatedCompositeFieldContainer[OverlapResult]
    overlap_threshold: float
    pose: FragmentPose
    def __init__(self, fragment: _Optional[_Union[FragmentInfo, _Mapping]] = ..., node_ids: _Optional[_Iterable[int]] = ..., node_keys: _Optional[_Iterable[str]] = ..., created: _Optional[bool] = ..., overlaps: _Optional[_Iterable[_Union[OverlapResult, _Mapping]]] = ..., overlap_threshold: _Optional[float] = ..., pose: _Optional[_Union[FragmentPose, _Mapping]] = ...) -> None: ...

class FragmentPose(_message.Message):
    __slots__ = ("fragment_id", "session", "transform", "component", "in_map_frame")
    FRAGMENT_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    TRANSFORM_FIELD_NUMBER: _ClassVar[int]
    COMPONENT_FIELD_NUMBER: _ClassVar[int]
    IN_MAP_FRAME_FIELD_NUMBER: _ClassVar[int]
    fragment_id: str
    session: str
    transform: Transform
    component: int
    in_map_frame: bool
    def __init__(self, fragment_id: _Optional[str] = ..., session: _Optional[str] = ..., transform: _Optional[_Union[Transform, _Mapping]] = ..., component: _Optional[int] = ..., in_map_frame: _Optional[bool] = ...) -> None: ...

class MatchNodesRequest(_message.Message):
    __slots__ = ("query", "scope", "top_k", "min_similarity")
    QUERY_FIELD_NUMBER: _ClassVar[int]
    SCOPE_FIELD_NUMBER: _ClassVar[int]
    TOP_K_FIELD_NUMBER: _ClassVar[int]
    MIN_SIMILARITY_FIELD_NUMBER: _ClassVar[int]
    query: FragmentQuery
    scope: Scope
    top_k: int
    min_similarity: float
    def __init__(self, query: _Optional[_Union[FragmentQuery, _Mapping]] = ..., scope: _Optional[_Union[Scope, _Mapping]] = ..., top_k: _Optional[int] = ..., min_similarity: _Optional[float] = ...) -> None: ...

class NodeMatch(_message.Message):
    __slots__ = ("node_id", "node_key", "fragment_id", "map_id", "session", "similarity", "rank")
    NODE_ID_FIELD_NUMBER: _ClassVar[int]
    NODE_KEY_FIELD_NUMBER: _ClassVar[int]
    FRAGMENT_ID_FIELD_NUMBER: _ClassVar[int]
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    SIMILARITY_FIELD_NUMBER: _ClassVar[int]
    RANK_FIELD_NUMBER: _ClassVar[int]
    node_id: int
    node_key: str
    fragment_id: str
    map_id: str
    session: str
    similarity: float
    rank: int
    def __init__(self, node_id: _Optional[int] = ..., node_key: _Optional[str] = ..., fragment_id: _Optional[str] = ..., map_id: _Optional[str] = ..., session: _Optional[str] = ..., similarity: _Optional[float] = ..., rank: _Optional[int] = ...) -> None: ...

class QueryNodeMatches(_message.Message):
    __slots__ = ("node_key", "matches")
    NODE_KEY_FIELD_NUMBER: _ClassVar[int]
    MATCHES_FIELD_NUMBER: _ClassVar[int]
    node_key: str
    matches: _containers.RepeatedCompositeFieldContainer[NodeMatch]
    def __init__(self, node_key: _Optional[str] = ..., matches: _Optional[_Iterable[_Union[NodeMatch, _Mapping]]] = ...) -> None: ...

class MatchNodesResponse(_message.Message):
    __slots__ = ("nodes", "model_version")
    NODES_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    nodes: _containers.RepeatedCompositeFieldContainer[QueryNodeMatches]
    model_version: str
    def __init__(self, nodes: _Optional[_Iterable[_Union[QueryNodeMatches, _Mapping]]] = ..., model_version: _Optional[str] = ...) -> None: ...

class ScoreOverlapRequest(_message.Message):
    __slots__ = ("query", "scope", "max_results")
    QUERY_FIELD_NUMBER: _ClassVar[int]
    SCOPE_FIELD_NUMBER: _ClassVar[int]
    MAX_RESULTS_FIELD_NUMBER: _ClassVar[int]
    query: FragmentQuery
    scope: Scope
    max_results: int
    def __init__(self, query: _Optional[_Union[FragmentQuery, _Mapping]] = ..., scope: _Optional[_Union[Scope, _Mapping]] = ..., max_results: _Optional[int] = ...) -> None: ...

class ScoreOverlapResponse(_message.Message):
    __slots__ = ("results", "overlap_threshold")
    RESULTS_FIELD_NUMBER: _ClassVar[int]
    OVERLAP_THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    results: _containers.RepeatedCompositeFieldContainer[OverlapResult]
    overlap_threshold: float
    def __init__(self, results: _Optional[_Iterable[_Union[OverlapResult, _Mapping]]] = ..., overlap_threshold: _Optional[float] = ...) -> None: ...

class AlignFragmentsRequest(_message.Message):
    __slots__ = ("source_fragment_id", "reference_fragment_id", "min_similarity")
    SOURCE_FRAGMENT_ID_FIELD_NUMBER: _ClassVar[int]
    REFERENCE_FRAGMENT_ID_FIELD_NUMBER: _ClassVar[int]
    MIN_SIMILARITY_FIELD_NUMBER: _ClassVar[int]
    source_fragment_id: str
    reference_fragment_id: str
    min_similarity: float
    def __init__(self, source_fragment_id: _Optional[str] = ..., reference_fragment_id: _Optional[str] = ..., min_similarity: _Optional[float] = ...) -> None: ...

class NodeCorrespondence(_message.Message):
    __slots__ = ("source_node_id", "source_node_key", "reference_node_id", "reference_node_key", "similarity")
    SOURCE_NODE_ID_FIELD_NUMBER: _ClassVar[int]
    SOURCE_NODE_KEY_FIELD_NUMBER: _ClassVar[int]
    REFERENCE_NODE_ID_FIELD_NUMBER: _ClassVar[int]
    REFERENCE_NODE_KEY_FIELD_NUMBER: _ClassVar[int]
    SIMILARITY_FIELD_NUMBER: _ClassVar[int]
    source_node_id: int
    source_node_key: str
    reference_node_id: int
    reference_node_key: str
    similarity: float
    def __init__(self, source_node_id: _Optional[int] = ..., source_node_key: _Optional[str] = ..., reference_node_id: _Optional[int] = ..., reference_node_key: _Optional[str] = ..., similarity: _Optional[float] = ...) -> None: ...

class AlignFragmentsResponse(_message.Message):
    __slots__ = ("matches", "alignment_score", "overlaps", "overlap_threshold", "registration")
    MATCHES_FIELD_NUMBER: _ClassVar[int]
    ALIGNMENT_SCORE_FIELD_NUMBER: _ClassVar[int]
    OVERLAPS_FIELD_NUMBER: _ClassVar[int]
    OVERLAP_THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    REGISTRATION_FIELD_NUMBER: _ClassVar[int]
    matches: _containers.RepeatedCompositeFieldContainer[NodeCorrespondence]
    alignment_score: float
    overlaps: bool
    overlap_threshold: float
    registration: Registration
    def __init__(self, matches: _Optional[_Iterable[_Union[NodeCorrespondence, _Mapping]]] = ..., alignment_score: _Optional[float] = ..., overlaps: _Optional[bool] = ..., overlap_threshold: _Optional[float] = ..., registration: _Optional[_Union[Registration, _Mapping]] = ...) -> None: ...

class GetUnifiedGraphRequest(_message.Message):
    __slots__ = ("map_id", "page_size", "include_points")
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    PAGE_SIZE_FIELD_NUMBER: _ClassVar[int]
    INCLUDE_POINTS_FIELD_NUMBER: _ClassVar[int]
    map_id: str
    page_size: int
    include_points: bool
    def __init__(self, map_id: _Optional[str] = ..., page_size: _Optional[int] = ..., include_points: _Optional[bool] = ...) -> None: ...

class NodeProvenance(_message.Message):
    __slots__ = ("node_id", "node_key", "fragment_id", "session", "similarity")
    NODE_ID_FIELD_NUMBER: _ClassVar[int]
    NODE_KEY_FIELD_NUMBER: _ClassVar[int]
    FRAGMENT_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    SIMILARITY_FIELD_NUMBER: _ClassVar[int]
    node_id: int
    node_key: str
    fragment_id: str
    session: str
    similarity: float
    def __init__(self, node_id: _Optional[int] = ..., node_key: _Optional[str] = ..., fragment_id: _Optional[str] = ..., session: _Optional[str] = ..., similarity: _Optional[float] = ...) -> None: ...

class FusedNode(_message.Message):
    __slots__ = ("cluster_id", "label", "caption", "box", "members", "component", "points")
    CLUSTER_ID_FIELD_NUMBER: _ClassVar[int]
    LABEL_FIELD_NUMBER: _ClassVar[int]
    CAPTION_FIELD_NUMBER: _ClassVar[int]
    BOX_FIELD_NUMBER: _ClassVar[int]
    MEMBERS_FIELD_NUMBER: _ClassVar[int]
    COMPONENT_FIELD_NUMBER: _ClassVar[int]
    POINTS_FIELD_NUMBER: _ClassVar[int]
    cluster_id: int
    label: str
    caption: str
    box: _fragment_pb2.Box
    members: _containers.RepeatedCompositeFieldContainer[NodeProvenance]
    component: int
    points: _fragment_pb2.PointCloud
    def __init__(self, cluster_id: _Optional[int] = ..., label: _Optional[str] = ..., caption: _Optional[str] = ..., box: _Optional[_Union[_fragment_pb2.Box, _Mapping]] = ..., members: _Optional[_Iterable[_Union[NodeProvenance, _Mapping]]] = ..., component: _Optional[int] = ..., points: _Optional[_Union[_fragment_pb2.PointCloud, _Mapping]] = ...) -> None: ...

class FusedEdge(_message.Message):
    __slots__ = ("source", "target", "relations")
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    TARGET_FIELD_NUMBER: _ClassVar[int]
    RELATIONS_FIELD_NUMBER: _ClassVar[int]
    source: int
    target: int
    relations: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, source: _Optional[int] = ..., target: _Optional[int] = ..., relations: _Optional[_Iterable[str]] = ...) -> None: ...

class UnifiedGraphPage(_message.Message):
    __slots__ = ("map_id", "page", "last", "nodes", "edges", "total_nodes", "merged", "poses")
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    PAGE_FIELD_NUMBER: _ClassVar[int]
    LAST_FIELD_NUMBER: _ClassVar[int]
    NODES_FIELD_NUMBER: _ClassVar[int]
    EDGES_FIELD_NUMBER: _ClassVar[int]
    TOTAL_NODES_FIELD_NUMBER: _ClassVar[int]
    MERGED_FIELD_NUMBER: _ClassVar[int]
    POSES_FIELD_NUMBER: _ClassVar[int]
    map_id: str
    page: int
    last: bool
    nodes: _containers.RepeatedCompositeFieldContainer[FusedNode]
    edges: _containers.RepeatedCompositeFieldContainer[FusedEdge]
    total_nodes: int
    merged: bool
    poses: _containers.RepeatedCompositeFieldContainer[FragmentPose]
    def __init__(self, map_id: _Optional[str] = ..., page: _Optional[int] = ..., last: _Optional[bool] = ..., nodes: _Optional[_Iterable[_Union[FusedNode, _Mapping]]] = ..., edges: _Optional[_Iterable[_Union[FusedEdge, _Mapping]]] = ..., total_nodes: _Optional[int] = ..., merged: _Optional[bool] = ..., poses: _Optional[_Iterable[_Union[FragmentPose, _Mapping]]] = ...) -> None: ...

class ListMapsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class MapInfo(_message.Message):
    __slots__ = ("map_id", "num_sessions", "num_fragments", "num_nodes")
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    NUM_SESSIONS_FIELD_NUMBER: _ClassVar[int]
    NUM_FRAGMENTS_FIELD_NUMBER: _ClassVar[int]
    NUM_NODES_FIELD_NUMBER: _ClassVar[int]
    map_id: str
    num_sessions: int
    num_fragments: int
    num_nodes: int
    def __init__(self, map_id: _Optional[str] = ..., num_sessions: _Optional[int] = ..., num_fragments: _Optional[int] = ..., num_nodes: _Optional[int] = ...) -> None: ...

class ListMapsResponse(_message.Message):
    __slots__ = ("maps",)
    MAPS_FIELD_NUMBER: _ClassVar[int]
    maps: _containers.RepeatedCompositeFieldContainer[MapInfo]
    def __init__(self, maps: _Optional[_Iterable[_Union[MapInfo, _Mapping]]] = ...) -> None: ...

class ListSessionsRequest(_message.Message):
    __slots__ = ("map_id",)
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    map_id: str
    def __init__(self, map_id: _Optional[str] = ...) -> None: ...

class SessionInfo(_message.Message):
    __slots__ = ("session", "num_fragments", "num_nodes")
    SESSION_FIELD_NUMBER: _ClassVar[int]
    NUM_FRAGMENTS_FIELD_NUMBER: _ClassVar[int]
    NUM_NODES_FIELD_NUMBER: _ClassVar[int]
    session: str
    num_fragments: int
    num_nodes: int
    def __init__(self, session: _Optional[str] = ..., num_fragments: _Optional[int] = ..., num_nodes: _Optional[int] = ...) -> None: ...

class ListSessionsResponse(_message.Message):
    __slots__ = ("sessions",)
    SESSIONS_FIELD_NUMBER: _ClassVar[int]
    sessions: _containers.RepeatedCompositeFieldContainer[SessionInfo]
    def __init__(self, sessions: _Optional[_Iterable[_Union[SessionInfo, _Mapping]]] = ...) -> None: ...

class ListFragmentsRequest(_message.Message):
    __slots__ = ("map_id", "session")
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    map_id: str
    session: str
    def __init__(self, map_id: _Optional[str] = ..., session: _Optional[str] = ...) -> None: ...

class ListFragmentsResponse(_message.Message):
    __slots__ = ("fragments",)
    FRAGMENTS_FIELD_NUMBER: _ClassVar[int]
    fragments: _containers.RepeatedCompositeFieldContainer[FragmentInfo]
    def __init__(self, fragments: _Optional[_Iterable[_Union[FragmentInfo, _Mapping]]] = ...) -> None: ...

class GetFragmentRequest(_message.Message):
    __slots__ = ("fragment_id",)
    FRAGMENT_ID_FIELD_NUMBER: _ClassVar[int]
    fragment_id: str
    def __init__(self, fragment_id: _Optional[str] = ...) -> None: ...

class GetFragmentResponse(_message.Message):
    __slots__ = ("info", "fragment", "node_ids")
    INFO_FIELD_NUMBER: _ClassVar[int]
    FRAGMENT_FIELD_NUMBER: _ClassVar[int]
    NODE_IDS_FIELD_NUMBER: _ClassVar[int]
    info: FragmentInfo
    fragment: _fragment_pb2.Fragment
    node_ids: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, info: _Optional[_Union[FragmentInfo, _Mapping]] = ..., fragment: _Optional[_Union[_fragment_pb2.Fragment, _Mapping]] = ..., node_ids: _Optional[_Iterable[int]] = ...) -> None: ...

class DeleteFragmentRequest(_message.Message):
    __slots__ = ("fragment_id",)
    FRAGMENT_ID_FIELD_NUMBER: _ClassVar[int]
    fragment_id: str
    def __init__(self, fragment_id: _Optional[str] = ...) -> None: ...

class DeleteFragmentResponse(_message.Message):
    __slots__ = ("fragment_id", "seq")
    FRAGMENT_ID_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    fragment_id: str
    seq: int
    def __init__(self, fragment_id: _Optional[str] = ..., seq: _Optional[int] = ...) -> None: ...

class DeleteSessionRequest(_message.Message):
    __slots__ = ("map_id", "session")
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    map_id: str
    session: str
    def __init__(self, map_id: _Optional[str] = ..., session: _Optional[str] = ...) -> None: ...

class DeleteSessionResponse(_message.Message):
    __slots__ = ("fragment_ids",)
    FRAGMENT_IDS_FIELD_NUMBER: _ClassVar[int]
    fragment_ids: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, fragment_ids: _Optional[_Iterable[str]] = ...) -> None: ...
