"""Domain <-> rows: a Fragment's nodes and edges as compact table rows, and back, bit for bit.

Blobs are little-endian C-order bytes; their row counts are stored beside them (every array has
3 columns), so decoding needs no pickle and no guessing.
"""

from __future__ import annotations

import dataclasses
import json
import struct

import numpy as np

from sgalign_client.fragment import NODE_BOUNDS, Box, Edge, Fragment, Mesh, Node
from sgalign_server.store.models import EdgeRow, FragmentRow, NodeRow

F32, F64, I32, I64, U8 = (np.dtype(t).newbyteorder("<") for t in ("f4", "f8", "i4", "i8", "u1"))

#: A stored fragment was validated at upload against the server's limits, which may be larger
#: than the defaults: decoding checks structure only.
STORED_LIMITS = dataclasses.replace(NODE_BOUNDS, max_nodes=100_000_000, max_edges=1_000_000_000)


def to_blob(arr: np.ndarray | None, dtype: np.dtype) -> bytes | None:
    if arr is None:
        return None
    return np.ascontiguousarray(arr, dtype=dtype).tobytes()


def from_blob(blob: bytes | None, dtype: np.dtype, rows: int, cols: int) -> np.ndarray | None:
    """A read-only array of shape (rows, cols) in native byte order (None stays None)."""
    if blob is None:
        return None
    arr = np.frombuffer(blob, dtype=dtype)
    if arr.size != rows * cols:
        raise ValueError(f"blob holds {arr.size} values, expected {rows} x {cols}")
    out = arr.reshape(rows, cols).astype(dtype.newbyteorder("="), copy=True)
    out.setflags(write=False)
    return out


def ids_to_blob(ids: np.ndarray) -> bytes:
    return np.ascontiguousarray(ids, dtype=I64).tobytes()


def ids_from_blob(blob: bytes) -> np.ndarray:
    """int64 (n,)."""
    return np.frombuffer(blob, dtype=I64).astype(np.int64)


def vectors_from_blob(blob: bytes, rows: int, dim: int) -> np.ndarray:
    """float32 (rows, dim), writable."""
    return np.frombuffer(blob, dtype=F32).astype(np.float32).reshape(rows, dim)


#: What ``json.dumps(value, sort_keys=True, ensure_ascii=False)`` uses, built once (dumps builds
#: an encoder per call when given options: half of a box-only node row's encoding time).
_ENCODER = json.JSONEncoder(sort_keys=True, ensure_ascii=False)


def _json(value: object) -> str:
    if not value:  # the common empty list / dict
        return "[]" if isinstance(value, list) else "{}" if isinstance(value, dict) else _ENCODER.encode(value)
    return _ENCODER.encode(value)


def node_values(node: Node, fragment_id: int, position: int) -> dict:
    """The column values of a node's row (for a bulk insert)."""
    box = None
    if node.box is not None:
        box = node.box.center.astype(F64).tobytes() + node.box.size.astype(F64).tobytes() + struct.pack("<d", node.box.yaw)
    return dict(
        fragment_id=fragment_id,
        position=position,
        key=node.id,
        label=node.label,
        caption=node.caption,
        referrals=_json(list(node.referrals)),
        attributes=_json(dict(node.attributes)),
        box=box,
        num_points=0 if node.points is None else int(node.points.shape[0]),
        points=to_blob(node.points, F32),
        colors=to_blob(node.colors, U8),
        num_vertices=0 if node.mesh is None else int(node.mesh.vertices.shape[0]),
        mesh_vertices=None if node.mesh is None else to_blob(node.mesh.vertices, F32),
        num_faces=0 if node.mesh is None else int(node.mesh.faces.shape[0]),
        mesh_faces=None if node.mesh is None else to_blob(node.mesh.faces, I32),
    )


def edge_values(fragment: Fragment, fragment_id: int) -> list[dict]:
    """The column values of a fragment's edge rows (for a bulk insert)."""
    position = {n.id: i for i, n in enumerate(fragment.nodes)}
    return [
        dict(fragment_id=fragment_id, position=i, source=position[e.source], target=position[e.target],
             relation=e.relation)
        for i, e in enumerate(fragment.edges)
    ]


def node_from_row(row: NodeRow) -> Node:
    box = None
    if row.box is not None:
        v = np.frombuffer(row.box, dtype=F64).astype(np.float64)
        box = Box(center=v[0:3], size=v[3:6], yaw=float(v[6]))
    mesh = None
    if row.mesh_vertices is not None:
        mesh = Mesh(
            vertices=from_blob(row.mesh_vertices, F32, row.num_vertices, 3),
            faces=from_blob(row.mesh_faces, I32, row.num_faces, 3),
        )
    return Node(
        id=row.key,
        points=from_blob(row.points, F32, row.num_points, 3),
        colors=from_blob(row.colors, U8, row.num_points, 3),
        mesh=mesh,
        caption=row.caption,
        referrals=tuple(json.loads(row.referrals)),
        box=box,
        label=row.label,
        attributes=json.loads(row.attributes),
    )


def fragment_from_rows(frag: FragmentRow, map_name: str, session_name: str,
                       nodes: list[NodeRow], edges: list[EdgeRow]) -> Fragment:
    """Nodes and edges must be sorted by position."""
    domain_nodes = tuple(node_from_row(r) for r in nodes)
    keys = [n.id for n in domain_nodes]
    domain_edges = tuple(Edge(source=keys[e.source], target=keys[e.target], relation=e.relation) for e in edges)
    return Fragment(
        nodes=domain_nodes,
        edges=domain_edges,
        map_id=map_name,
        session=session_name,
        key=frag.key,
        frame=frag.frame,
        timestamp=frag.timestamp,
        attributes=json.loads(frag.attributes),
        limits=STORED_LIMITS,
    )


def fragment_attributes_json(fragment: Fragment) -> str:
    return _json(dict(fragment.attributes))
