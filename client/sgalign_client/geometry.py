"""Rigid transforms of points, boxes and whole fragments (numpy only).

A transform is a float64 (4, 4) homogeneous matrix ``T`` mapping column vectors:
``x_to = T[:3, :3] @ x_from + T[:3, 3]``. ``T_b_from_a`` maps frame a into frame b.
"""

from __future__ import annotations

import math

import numpy as np

from sgalign_client.fragment import Box, Fragment, Mesh, Node


def yaw_matrix(yaw: float) -> np.ndarray:
    """Rotation about +z, float64 (3, 3)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_transform(rotation: np.ndarray | None = None, translation=None) -> np.ndarray:
    """A (4, 4) transform from a (3, 3) rotation and a (3,) translation."""
    T = np.eye(4)
    if rotation is not None:
        T[:3, :3] = rotation
    if translation is not None:
        T[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return T


def yaw_transform(yaw: float, translation=(0.0, 0.0, 0.0)) -> np.ndarray:
    return make_transform(yaw_matrix(yaw), translation)


def invert(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return make_transform(R.T, -R.T @ t)


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Transform a (N, 3) array; keeps its dtype."""
    pts = np.asarray(points)
    out = pts.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    return out.astype(pts.dtype if pts.dtype.kind == "f" else np.float64)


def is_yaw_only(T: np.ndarray, tol: float = 1e-6) -> bool:
    """True when the rotation keeps +z fixed (a rotation about gravity)."""
    return bool(abs(T[2, 2] - 1.0) < tol)


def rotation_yaw(R: np.ndarray) -> float:
    return math.atan2(R[1, 0], R[0, 0])


def transform_box(T: np.ndarray, box: Box) -> Box:
    """Under a yaw-only transform the box is exact; otherwise the gravity-aligned box of its
    transformed corners (a box cannot stay gravity-aligned under a tilt)."""
    if is_yaw_only(T):
        return Box(center=apply(T, box.center[None])[0], size=box.size, yaw=box.yaw + rotation_yaw(T[:3, :3]))
    return Box.from_points(apply(T, box.corners()))


def transform_node(T: np.ndarray, node: Node) -> Node:
    changes: dict[str, object] = {}
    if node.points is not None:
        changes["points"] = apply(T, node.points)
    if node.mesh is not None:
        changes["mesh"] = Mesh(vertices=apply(T, node.mesh.vertices), faces=node.mesh.faces)
    if node.box is not None:
        changes["box"] = transform_box(T, node.box)
    return node.replace(**changes) if changes else node


def transform_fragment(T: np.ndarray, fragment: Fragment, frame: str | None = None) -> Fragment:
    """Every coordinate of ``fragment`` mapped by ``T``; text, edges and ids unchanged."""
    nodes = tuple(transform_node(T, n) for n in fragment.nodes)
    return fragment.replace(nodes=nodes, frame=fragment.frame if frame is None else frame)


def node_centroid(node: Node) -> np.ndarray | None:
    """The best available position of a node: box centre, else mean of points, else of mesh vertices."""
    if node.box is not None:
        return np.asarray(node.box.center, dtype=np.float64)
    if node.points is not None:
        return node.points.astype(np.float64).mean(axis=0)
    if node.mesh is not None:
        return node.mesh.vertices.astype(np.float64).mean(axis=0)
    return None


def rotation_error_deg(R_est: np.ndarray, R_true: np.ndarray) -> float:
    """Geodesic angle between two rotations, degrees."""
    cos = (np.trace(R_est.T @ R_true) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(cos, -1.0, 1.0))))
