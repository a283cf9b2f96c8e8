"""The scene-graph domain model: a robot's partial scene graph (a fragment), its nodes and edges.

Everything here is numpy only, so a robot can build and validate fragments without the server's
dependencies. Values are immutable: arrays are converted once, checked, and made read-only.

Units and frames: coordinates are metres in the fragment's own frame (``Fragment.frame``), with
gravity along -z (so +z is up). Boxes are gravity-aligned: a centre, a size (extent along the box's
own x, y, z) and a yaw (radians, rotation about +z).

Validation happens at construction. A violation raises :class:`ValidationError`, whose ``field``
names the node and the field, e.g. ``nodes["chair_3"].point_cloud: contains NaN``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Iterable, Mapping

import numpy as np

#: The five modalities. S (structure) is present when a node has a box: its features come from
#: the box and, when the fragment has edges, from its neighbours.
MODALITIES: tuple[str, ...] = ("P", "M", "S", "T", "R")


class ValidationError(ValueError):
    """A fragment, node or edge that breaks the model's rules.

    Attributes:
        field: the path of the offending value, e.g. ``nodes["chair_3"].point_cloud``.
        reason: what is wrong with it.
    """

    def __init__(self, field: str, reason: str):
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}")


class LimitExceeded(ValidationError):
    """A value larger than a configured limit (maps to RESOURCE_EXHAUSTED at the service edge)."""


@dataclass(frozen=True)
class Limits:
    """Size bounds checked at construction. The defaults suit one room scanned by one robot."""

    max_nodes: int = 2_000  # nodes per fragment
    max_edges: int = 50_000  # edges per fragment
    max_points: int = 200_000  # points per node
    max_vertices: int = 200_000  # vertices per mesh
    max_faces: int = 400_000  # faces per mesh
    max_string: int = 2_000  # characters in a caption, referral, label, id or attribute
    max_referrals: int = 64  # referrals per node
    max_attributes: int = 64  # free attributes per node or fragment


DEFAULT_LIMITS = Limits()

#: What a Node checks on its own: structure, and sizes no real object reaches. The configurable
#: limits are checked by the Fragment that holds the node (``Fragment(limits=...)``).
NODE_BOUNDS = Limits(max_points=10_000_000, max_vertices=10_000_000, max_faces=20_000_000,
                     max_string=100_000, max_referrals=10_000, max_attributes=10_000)
#: The fields of Limits that bound one node (Node.validate reads these only).
_NODE_LEVEL_LIMITS = ("max_points", "max_vertices", "max_faces", "max_string", "max_referrals", "max_attributes")


def _check_str(value: object, path: str, limits: Limits, *, allow_empty: bool = True) -> str:
    if not isinstance(value, str):
        raise ValidationError(path, f"must be a string, got {type(value).__name__}")
    if not allow_empty and not value.strip():
        raise ValidationError(path, "must not be empty")
    if len(value) > limits.max_string:
        raise LimitExceeded(path, f"{len(value)} characters exceed the limit of {limits.max_string}")
    if "\x00" in value:
        raise ValidationError(path, "contains a NUL character")
    return value


def _check_attrs(attrs: Mapping[str, str] | None, path: str, limits: Limits) -> dict[str, str]:
    attrs = dict(attrs or {})
    if len(attrs) > limits.max_attributes:
        raise LimitExceeded(path, f"{len(attrs)} attributes exceed the limit of {limits.max_attributes}")
    for k in sorted(attrs):
        _check_str(k, f"{path}[{k!r}]", limits, allow_empty=False)
        _check_str(attrs[k], f"{path}[{k!r}]", limits)
    return attrs


def _as_array(value: object, path: str, dtype: np.dtype, cols: int, max_rows: int, *, min_rows: int = 1) -> np.ndarray:
    """Convert to a read-only C-contiguous (rows, cols) array of ``dtype``, checking it strictly.

    Floating input must be finite; integer input may be given for float fields. Integer fields
    refuse non-integral or out-of-range values instead of wrapping them.
    """
    arr = np.asarray(value)
    if arr.ndim != 2 or arr.shape[1] != cols:
        raise ValidationError(path, f"must have shape (N, {cols}), got {tuple(arr.shape)}")
    if arr.shape[0] < min_rows:
        raise ValidationError(path, f"has {arr.shape[0]} rows, needs at least {min_rows}")
    if arr.shape[0] > max_rows:
        raise LimitExceeded(path, f"{arr.shape[0]} rows exceed the limit of {max_rows}")
    if arr.dtype.kind not in "biuf":
        raise ValidationError(path, f"must be numeric, got dtype {arr.dtype}")
    if np.dtype(dtype).kind == "f":
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            bad = "NaN" if np.isnan(arr).any() else "Inf"
            raise ValidationError(path, f"contains {bad}")
        out = arr.astype(dtype, copy=False)
        if not np.isfinite(out).all():
            raise ValidationError(path, f"overflows {np.dtype(dtype).name}")
    else:
        if arr.dtype.kind == "f":
            if not np.isfinite(arr).all() or (arr != np.round(arr)).any():
                raise ValidationError(path, "must hold integers")
        info = np.iinfo(dtype)
        if arr.size and (arr.min() < info.min or arr.max() > info.max):
            raise ValidationError(path, f"values out of range for {np.dtype(dtype).name}")
        out = arr.astype(dtype, copy=False)
    out = np.ascontiguousarray(out)
    if out is arr and arr.flags.writeable:
        out = out.copy()  # never alias the caller's writable buffer
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class Box:
    """A gravity-aligned 3D box. ``center`` and ``size`` are float64 (3,) metres; ``yaw`` radians about +z."""

    center: np.ndarray
    size: np.ndarray
    yaw: float = 0.0

    def __post_init__(self) -> None:
        self._validate("box")

    def _validate(self, path: str) -> None:
        for name in ("center", "size"):
            arr = getattr(self, name)
            # Checked before (a read-only float64 (3,) array of its own, as set below): the node and
            # the fragment that hold the box check it again, so keep that cheap (3 Python floats).
            kept = (isinstance(arr, np.ndarray) and arr.dtype == np.float64 and arr.shape == (3,)
                    and arr.flags.owndata and not arr.flags.writeable)
            if not kept:
                arr = np.asarray(arr, dtype=np.float64).reshape(-1)
                if arr.shape != (3,):
                    raise ValidationError(f"{path}.{name}", f"must have 3 values, got {arr.size}")
            values = arr.tolist()
            if not all(map(math.isfinite, values)):
                raise ValidationError(f"{path}.{name}", "contains NaN or Inf")
            if name == "size" and min(values) < 0:
                raise ValidationError(f"{path}.size", "must not be negative")
            if not kept:
                arr = arr.copy()
                arr.setflags(write=False)
                object.__setattr__(self, name, arr)
        yaw = float(self.yaw)
        if not math.isfinite(yaw):
            raise ValidationError(f"{path}.yaw", "must be finite")
        object.__setattr__(self, "yaw", yaw)

    @staticmethod
    def from_min_max(lo: Iterable[float], hi: Iterable[float]) -> "Box":
        lo_a, hi_a = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        return Box(center=(lo_a + hi_a) / 2.0, size=hi_a - lo_a)

    @staticmethod
    def from_points(points: np.ndarray) -> "Box":
        """The axis-aligned box (yaw 0) of a (N, 3) point set."""
        pts = np.asarray(points, dtype=np.float64)
        return Box.from_min_max(pts.min(axis=0), pts.max(axis=0))

    def corners(self) -> np.ndarray:
        """The 8 corners, float64 (8, 3), in the fragment frame."""
        sx, sy, sz = self.size / 2.0
        local = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return local @ rot.T + self.center

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, Box)
            and np.array_equal(self.center, other.center)
            and np.array_equal(self.size, other.size)
            and self.yaw == other.yaw
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh: ``vertices`` float32 (V, 3) metres, ``faces`` int32 (F, 3) vertex indices."""

    vertices: np.ndarray
    faces: np.ndarray

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, Mesh)
            and np.array_equal(self.vertices, other.vertices)
            and np.array_equal(self.faces, other.faces)
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class Node:
    """One object instance with any non-empty subset of the modalities.

    Args:
        id: unique within its fragment.
        points: object point cloud P, float32 (N, 3) metres in the fragment frame.
        colors: optional uint8 (N, 3) RGB camera colour, one row per point.
        mesh: CAD-like mesh M.
        caption: text caption T.
        referrals: spatial referrals R, sentences placing the object in its scene.
        box: the object's gravity-aligned box (feeds the structure modality S).
        label: a class hint; never required and never needed by the encoder.
        attributes: free string attributes.
    """

    id: str
    points: np.ndarray | None = None
    colors: np.ndarray | None = None
    mesh: Mesh | None = None
    caption: str | None = None
    referrals: tuple[str, ...] = ()
    box: Box | None = None
    label: str | None = None
    attributes: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.validate(NODE_BOUNDS)

    def validate(self, limits: Limits) -> None:
        """Check (and normalise) every field against ``limits``; raises :class:`ValidationError`."""
        if not isinstance(self.id, str) or not self.id.strip():
            raise ValidationError("nodes[?].id", f"must be a non-empty string, got {self.id!r}")
        path = f"nodes[{self.id!r}]".replace("'", '"')
        _check_str(self.id, f"{path}.id", limits)
        set_ = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731
        if self.points is not None:
            set_("points", _as_array(self.points, f"{path}.point_cloud", np.float32, 3, limits.max_points))
        if self.colors is not None:
            if self.points is None:
                raise ValidationError(f"{path}.colors", "given without a point cloud")
            colors = _as_array(self.colors, f"{path}.colors", np.uint8, 3, limits.max_points)
            if colors.shape[0] != self.points.shape[0]:
                raise ValidationError(
                    f"{path}.colors", f"has {colors.shape[0]} rows for {self.points.shape[0]} points"
                )
            set_("colors", colors)
        if self.mesh is not None:
            if not isinstance(self.mesh, Mesh):
                raise ValidationError(f"{path}.mesh", "must be a Mesh")
            verts = _as_array(self.mesh.vertices, f"{path}.mesh.vertices", np.float32, 3, limits.max_vertices, min_rows=3)
            faces = _as_array(self.mesh.faces, f"{path}.mesh.faces", np.int32, 3, limits.max_faces)
            if faces.min() < 0 or faces.max() >= verts.shape[0]:
                raise ValidationError(f"{path}.mesh.faces", f"index out of range for {verts.shape[0]} vertices")
            object.__setattr__(self.mesh, "vertices", verts)
            object.__setattr__(self.mesh, "faces", faces)
        if self.caption is not None:
            _check_str(self.caption, f"{path}.caption", limits, allow_empty=False)
        refs = self.referrals
        if isinstance(refs, str) or not isinstance(refs, (list, tuple)):
            raise ValidationError(f"{path}.referrals", "must be a list of strings")
        if len(refs) > limits.max_referrals:
            raise LimitExceeded(f"{path}.referrals", f"{len(refs)} referrals exceed the limit of {limits.max_referrals}")
        for i, r in enumerate(refs):
            _check_str(r, f"{path}.referrals[{i}]", limits, allow_empty=False)
        set_("referrals", tuple(refs))
        if self.box is not None:
            if not isinstance(self.box, Box):
                raise ValidationError(f"{path}.box", "must be a Box")
            self.box._validate(f"{path}.box")
        if self.label is not None:
            _check_str(self.label, f"{path}.label", limits)
        set_("attributes", _check_attrs(self.attributes, f"{path}.attributes", limits))
        if (self.points is None and self.mesh is None and self.box is None and self.caption is None
                and not self.referrals):  # no modality (see `modalities`)
            raise ValidationError(path, "has no modality (needs a point cloud, mesh, caption, referrals or box)")

    @property
    def modalities(self) -> frozenset[str]:
        """The modalities this node carries, a subset of :data:`MODALITIES`."""
        present = {
            "P": self.points is not None,
            "M": self.mesh is not None,
            "S": self.box is not None,
            "T": self.caption is not None,
            "R": len(self.referrals) > 0,
        }
        return frozenset(k for k, v in present.items() if v)

    def replace(self, **changes: object) -> "Node":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Node):
            return NotImplemented
        arrays_equal = all(
            (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))
            for a, b in ((self.points, other.points), (self.colors, other.colors))
        )
        return arrays_equal and (
            self.id, self.mesh, self.caption, self.referrals, self.box, self.label, dict(self.attributes)
        ) == (other.id, other.mesh, other.caption, other.referrals, other.box, other.label, dict(other.attributes))

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class Edge:
    """A directed relationship ``source --relation--> target`` between two nodes of one fragment."""

    source: str
    target: str
    relation: str = "related to"


@dataclass(frozen=True)
class Fragment:
    """One robot's partial scene graph.

    Args:
        nodes: the objects; ids unique.
        edges: relationships between them; endpoints must exist, no self-loops.
        map_id: the shared map this fragment belongs to.
        session: the session (one robot's run) that produced it.
        key: a client-chosen key that makes uploads idempotent.
        frame: the name of the coordinate frame of every coordinate in the fragment.
        timestamp: seconds since the epoch when the fragment was captured (0 = unknown).
        attributes: free string metadata.
    """

    nodes: tuple[Node, ...]
    edges: tuple[Edge, ...] = ()
    map_id: str = ""
    session: str = ""
    key: str = ""
    frame: str = ""
    timestamp: float = 0.0
    attributes: Mapping[str, str] = field(default_factory=dict)
    limits: Limits = field(default=DEFAULT_LIMITS, compare=False, repr=False)

    def __post_init__(self) -> None:
        self.validate(self.limits)

    def validate(self, limits: Limits) -> None:
        """Check the whole fragment against ``limits``; raises :class:`ValidationError`."""
        nodes, edges = tuple(self.nodes), tuple(self.edges)
        if len(nodes) > limits.max_nodes:
            raise LimitExceeded("nodes", f"{len(nodes)} nodes exceed the limit of {limits.max_nodes}")
        if len(edges) > limits.max_edges:
            raise LimitExceeded("edges", f"{len(edges)} edges exceed the limit of {limits.max_edges}")
        seen: set[str] = set()
        # A Node checked itself against NODE_BOUNDS when it was made; limits no stricter than those
        # for every per-node bound (e.g. the store's) would check nothing more, so the nodes are
        # not walked again (reading a stored fragment: 40 % of its decoding).
        recheck = any(getattr(limits, f) < getattr(NODE_BOUNDS, f) for f in _NODE_LEVEL_LIMITS)
        for i, node in enumerate(nodes):
            if not isinstance(node, Node):
                raise ValidationError(f"nodes[{i}]", "must be a Node")
            if recheck:
                node.validate(limits)
            if node.id in seen:
                raise ValidationError(f'nodes["{node.id}"].id', "duplicate node id")
            seen.add(node.id)
        for i, e in enumerate(edges):
            if not isinstance(e, Edge):
                raise ValidationError(f"edges[{i}]", "must be an Edge")
            for end in ("source", "target"):
                value = getattr(e, end)
                if not isinstance(value, str) or value not in seen:
                    raise ValidationError(f"edges[{i}].{end}", f"unknown node id {value!r}")
            if e.source == e.target:
                raise ValidationError(f"edges[{i}]", f"self-loop on node {e.source!r}")
            _check_str(e.relation, f"edges[{i}].relation", limits, allow_empty=False)
        for name in ("map_id", "session", "key", "frame"):
            _check_str(getattr(self, name), name, limits)
        ts = float(self.timestamp)
        if not math.isfinite(ts):
            raise ValidationError("timestamp", "must be finite")
        object.__setattr__(self, "timestamp", ts)
        object.__setattr__(self, "nodes", nodes)
        object.__setattr__(self, "edges", edges)
        object.__setattr__(self, "attributes", _check_attrs(self.attributes, "attributes", limits))

    # -- queries -------------------------------------------------------------------------------
    @property
    def node_ids(self) -> list[str]:
        return [n.id for n in self.nodes]

    def node(self, node_id: str) -> Node:
        for n in self.nodes:
            if n.id == node_id:
                return n
        raise KeyError(node_id)

    @property
    def modalities(self) -> frozenset[str]:
        """Every modality carried by at least one node."""
        out: set[str] = set()
        for n in self.nodes:
            out |= n.modalities
        return frozenset(out)

    def replace(self, **changes: object) -> "Fragment":
        return dataclasses.replace(self, **changes)

    def with_modalities(self, keep: Iterable[str]) -> "Fragment":
        """A copy that keeps only the modalities in ``keep``; nodes left with none are dropped
        (with their edges). Edges are structure: they are kept only when ``S`` is kept."""
        from sgalign_client.modalities import restrict_modalities

        return restrict_modalities(self, keep)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Fragment):
            return NotImplemented
        return (self.nodes, self.edges, self.map_id, self.session, self.key, self.frame, self.timestamp, dict(self.attributes)) == (
            other.nodes, other.edges, other.map_id, other.session, other.key, other.frame, other.timestamp, dict(other.attributes)
        )

    __hash__ = None  # type: ignore[assignment]
