"""Spatial regions of a scan and the cropping of its objects to them.

A region is a vertical slab of the floor plane: the points x with ``lo <= d . x_xy <= hi`` for a
unit direction ``d`` in the floor plane (either bound may be infinite). Gravity stays +z, so a
region never cuts an object horizontally.

Cropping an object to a region:
- a point cloud keeps only the points inside (colours follow their points);
- a box (any yaw) is clipped exactly in the floor plane: the rectangle is cut by the slab's two
  lines and the clipped polygon's extent in the box's own axes is the new box (same yaw, same z);
  its kept *volume share* is the clipped polygon's area over the rectangle's;
- a mesh is a clean CAD-like model of the whole object and is kept whole;
- captions, referrals, label and attributes are carried over.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sgalign_client.fragment import Box, Node


@dataclass(frozen=True)
class Slab:
    """The region ``lo <= direction . (x, y) <= hi``; ``direction`` float64 (2,) unit vector."""

    direction: np.ndarray
    lo: float = -math.inf
    hi: float = math.inf

    def contains(self, xyz: np.ndarray) -> np.ndarray:
        """bool (N,) for float (N, 3) points."""
        s = np.asarray(xyz, dtype=np.float64)[:, :2] @ self.direction
        return (s >= self.lo) & (s <= self.hi)

    def intersect(self, other: "Slab") -> "Slab":
        assert np.allclose(self.direction, other.direction), "slabs of different directions"
        return Slab(self.direction, max(self.lo, other.lo), min(self.hi, other.hi))


def box_rectangle(box: Box) -> np.ndarray:
    """The box's footprint corners, float64 (4, 2), counter-clockwise."""
    hx, hy = box.size[0] / 2.0, box.size[1] / 2.0
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    return local @ np.array([[c, s], [-s, c]]) + box.center[:2]


def _clip_polygon(poly: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    """Sutherland-Hodgman against the half-plane ``normal . p <= offset``; float64 (K, 2)."""
    if len(poly) == 0:
        return poly
    out = []
    vals = poly @ normal - offset
    for i in range(len(poly)):
        p, q = poly[i], poly[(i + 1) % len(poly)]
        vp, vq = vals[i], vals[(i + 1) % len(poly)]
        if vp <= 0:
            out.append(p)
        if (vp < 0 < vq) or (vq < 0 < vp):
            out.append(p + (q - p) * (vp / (vp - vq)))
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def polygon_area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def clip_rectangle(box: Box, slab: Slab) -> np.ndarray:
    """The part of the box's footprint inside the slab, float64 (K, 2) (K = 0 when disjoint)."""
    poly = box_rectangle(box)
    if math.isfinite(slab.hi):
        poly = _clip_polygon(poly, slab.direction, slab.hi)
    if math.isfinite(slab.lo):
        poly = _clip_polygon(poly, -slab.direction, -slab.lo)
    return poly


def box_share_in(box: Box, slab: Slab) -> float:
    """The share of the box's volume inside the slab, in [0, 1]."""
    full = float(box.size[0] * box.size[1])
    if full <= 0.0:  # a degenerate (flat) footprint: inside or not by its centre
        return float(slab.contains(box.center[None])[0])
    return min(1.0, polygon_area(clip_rectangle(box, slab)) / full)


def clip_box(box: Box, slab: Slab) -> tuple[Box | None, float]:
    """(the box clipped to the slab, its kept volume share); (None, 0.0) when disjoint."""
    share = box_share_in(box, slab)
    if share <= 0.0:
        return None, 0.0
    if share >= 1.0 - 1e-9:
        return box, 1.0
    poly = clip_rectangle(box, slab)
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    local = (poly - box.center[:2]) @ np.array([[c, -s], [s, c]])  # into the box's own axes
    lo, hi = local.min(axis=0), local.max(axis=0)
    mid = (lo + hi) / 2.0
    center_xy = box.center[:2] + np.array([c * mid[0] - s * mid[1], s * mid[0] + c * mid[1]])
    center = np.array([center_xy[0], center_xy[1], box.center[2]])
    size = np.array([hi[0] - lo[0], hi[1] - lo[1], box.size[2]])
    return Box(center=center, size=size, yaw=box.yaw), share


@dataclass(frozen=True)
class CropResult:
    """One node cropped to a region: the new node (None when dropped) and what it kept."""

    node: Node | None
    kept_points: np.ndarray | None  # bool (N,) mask over the original points, or None
    volume_share: float  # kept share of the box volume (1.0 for nodes without a box)


def crop_node(node: Node, slab: Slab, *, min_points: int, min_volume_share: float) -> CropResult:
    """Crop one node to ``slab`` and apply the size floor.

    A node with points survives with at least ``min_points`` points inside; a node with a box but
    no points survives with at least ``min_volume_share`` of its box volume inside; any other node
    (mesh or text only) survives when its centroid is inside.
    """
    changes: dict[str, object] = {}
    mask = None
    share = 1.0
    if node.points is not None:
        mask = slab.contains(node.points)
        n_in = int(mask.sum())
        if n_in < min_points:
            return CropResult(None, mask, 0.0)
        if n_in < len(mask):
            changes["points"] = node.points[mask]
            if node.colors is not None:
                changes["colors"] = node.colors[mask]
    if node.box is not None:
        box, share = clip_box(node.box, slab)
        if node.points is None and share < min_volume_share:
            return CropResult(None, None, share)
        if box is None:  # points inside but the box misses the region: rebuild from the points
            box = Box.from_points(changes.get("points", node.points))
        if box is not node.box:
            changes["box"] = box
    elif node.points is None:
        centre = None
        if node.mesh is not None:
            centre = node.mesh.vertices.astype(np.float64).mean(axis=0)
        if centre is None or not slab.contains(centre[None])[0]:
            return CropResult(None, None, 0.0)
    return CropResult(node.replace(**changes) if changes else node, mask, share)
