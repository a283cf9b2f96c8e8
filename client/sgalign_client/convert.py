"""Domain <-> protobuf. Arrays travel as packed little-endian bytes (see fragment.proto).

``fragment_from_proto`` is the service's first line of validation: a wrong byte length, a bad
shape or a NaN raises :class:`ValidationError` naming the node and the field.
"""

from __future__ import annotations

import numpy as np

from sgalign.v1 import fragment_pb2 as pb
from sgalign_client.fragment import DEFAULT_LIMITS, Box, Edge, Fragment, LimitExceeded, Limits, Mesh, Node, ValidationError

_F32 = np.dtype("<f4")
_I32 = np.dtype("<i4")
_U8 = np.dtype("u1")


def _unpack(data: bytes, rows: int, dtype: np.dtype, path: str, max_rows: int) -> np.ndarray:
    if rows > max_rows:
        raise LimitExceeded(path, f"{rows} rows exceed the limit of {max_rows}")
    expected = rows * 3 * dtype.itemsize
    if len(data) != expected:
        raise ValidationError(path, f"has {len(data)} bytes, expected {expected} for {rows} rows of 3 {dtype.name}")
    return np.frombuffer(data, dtype=dtype).reshape(rows, 3)


def _pack(arr: np.ndarray, dtype: np.dtype) -> bytes:
    return np.ascontiguousarray(arr, dtype=dtype).tobytes()


def node_to_proto(node: Node) -> pb.Node:
    msg = pb.Node(id=node.id, referrals=list(node.referrals), attributes=dict(node.attributes))
    if node.points is not None:
        msg.point_cloud.num_points = node.points.shape[0]
        msg.point_cloud.xyz = _pack(node.points, _F32)
        if node.colors is not None:
            msg.point_cloud.rgb = _pack(node.colors, _U8)
    if node.mesh is not None:
        msg.mesh.num_vertices = node.mesh.vertices.shape[0]
        msg.mesh.vertices = _pack(node.mesh.vertices, _F32)
        msg.mesh.num_faces = node.mesh.faces.shape[0]
        msg.mesh.faces = _pack(node.mesh.faces, _I32)
    if node.caption is not None:
        msg.caption = node.caption
    if node.box is not None:
        msg.box.center.extend(float(v) for v in node.box.center)
        msg.box.size.extend(float(v) for v in node.box.size)
        msg.box.yaw = node.box.yaw
    if node.label is not None:
        msg.label = node.label
    return msg


def node_from_proto(msg: pb.Node, limits: Limits = DEFAULT_LIMITS, index: int = 0) -> Node:
    path = f'nodes["{msg.id}"]' if msg.id else f"nodes[{index}]"
    if not msg.id:
        raise ValidationError(f"{path}.id", "must not be empty")
    points = colors = mesh = None
    if msg.HasField("point_cloud"):
        pc = msg.point_cloud
        if pc.num_points == 0:
            raise ValidationError(f"{path}.point_cloud", "0 points (leave the field unset instead)")
        points = _unpack(pc.xyz, pc.num_points, _F32, f"{path}.point_cloud.xyz", limits.max_points)
        if pc.rgb:
            colors = _unpack(pc.rgb, pc.num_points, _U8, f"{path}.point_cloud.rgb", limits.max_points)
    if msg.HasField("mesh"):
        m = msg.mesh
        verts = _unpack(m.vertices, m.num_vertices, _F32, f"{path}.mesh.vertices", limits.max_vertices)
        faces = _unpack(m.faces, m.num_faces, _I32, f"{path}.mesh.faces", limits.max_faces)
        mesh = Mesh(vertices=verts, faces=faces)
    has_box = msg.HasField("box")
    if has_box and (len(msg.box.center) != 3 or len(msg.box.size) != 3):
        raise ValidationError(f"{path}.box", "center and size need 3 values each")
    try:
        box = Box(center=np.array(msg.box.center), size=np.array(msg.box.size), yaw=msg.box.yaw) if has_box else None
        return Node(
            id=msg.id,
            points=points,
            colors=colors,
            mesh=mesh,
            caption=msg.caption if msg.HasField("caption") else None,
            referrals=tuple(msg.referrals),
            box=box,
            label=msg.label if msg.HasField("label") else None,
            attributes=dict(msg.attributes),
        )
    except ValidationError as e:
        if e.field.startswith("box"):  # Box validates before it knows its node
            raise type(e)(f"{path}.{e.field}", e.reason) from None
        raise


def fragment_to_proto(fragment: Fragment) -> pb.Fragment:
    return pb.Fragment(
        map_id=fragment.map_id,
        session=fragment.session,
        key=fragment.key,
        frame=fragment.frame,
        timestamp=fragment.timestamp,
        attributes=dict(fragment.attributes),
        nodes=[node_to_proto(n) for n in fragment.nodes],
        edges=[pb.Edge(source=e.source, target=e.target, relation=e.relation) for e in fragment.edges],
    )


def fragment_from_proto(msg: pb.Fragment, limits: Limits = DEFAULT_LIMITS) -> Fragment:
    """Decode and validate; raises :class:`ValidationError` with the field path."""
    if len(msg.nodes) > limits.max_nodes:
        raise LimitExceeded("nodes", f"{len(msg.nodes)} nodes exceed the limit of {limits.max_nodes}")
    if len(msg.edges) > limits.max_edges:
        raise LimitExceeded("edges", f"{len(msg.edges)} edges exceed the limit of {limits.max_edges}")
    nodes = tuple(node_from_proto(n, limits, i) for i, n in enumerate(msg.nodes))
    edges = tuple(Edge(source=e.source, target=e.target, relation=e.relation) for e in msg.edges)
    return Fragment(
        nodes=nodes,
        edges=edges,
        map_id=msg.map_id,
        session=msg.session,
        key=msg.key,
        frame=msg.frame,
        timestamp=msg.timestamp,
        attributes=dict(msg.attributes),
        limits=limits,
    )
