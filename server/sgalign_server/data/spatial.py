"""Pairwise spatial relations between the objects of one fragment (view-independent only).

Every object is reduced to its gravity-aligned bounding box in the fragment frame (from its box's
corners, else its points, else its mesh). All tests below are between those boxes and are
invariant to a rotation about +z of the whole fragment up to the axis-alignment of the boxes,
and to any translation, so they mean the same in a robot's frame and in the map's:

- ``on[i, j]``: i rests on top of j (i's bottom within ``support_tol`` of j's top, most of i's
  footprint over j, i higher than j; for a flat wide j such as a floor, i's bottom anywhere
  within j's height);
- ``gap[i, j]``: the distance between the two boxes (0 when they touch or intersect);
- ``above[i, j]``: i entirely higher than j with overlapping footprints;
- ``centre distance`` for nearest neighbours, closest/farthest and "between".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sgalign_client.fragment import Fragment, Node


def node_extent(node: Node) -> tuple[np.ndarray, np.ndarray] | None:
    """(lo, hi), float64 (3,) each: the node's gravity-aligned bounding box, or None."""
    if node.box is not None:
        corners = node.box.corners()
        return corners.min(axis=0), corners.max(axis=0)
    pts = node.points if node.points is not None else (node.mesh.vertices if node.mesh is not None else None)
    if pts is None:
        return None
    pts = pts.astype(np.float64)
    return pts.min(axis=0), pts.max(axis=0)


@dataclass(frozen=True)
class SpatialLayout:
    """The geometry of a fragment's placeable nodes, and their pairwise relations.

    Attributes:
        ids: the node ids with geometry, in fragment order (length K).
        labels: their labels ("object" when a node has none).
        lo, hi: float64 (K, 3) bounding boxes.
        centre: float64 (K, 3).
        gap: float64 (K, K) box-to-box distances (0 on the diagonal).
        dist: float64 (K, K) centre distances in the floor plane.
        footprint_share: float64 (K, K), [i, j] = share of i's footprint over j's.
        on: bool (K, K), i rests on j.
        above: bool (K, K), i entirely above j with overlapping footprints, not resting on it.
        flat: bool (K,), height below a quarter of the smaller footprint side (a floor, a rug).
        area: float64 (K,) footprint areas, square metres.
    """

    ids: tuple[str, ...]
    labels: tuple[str, ...]
    lo: np.ndarray
    hi: np.ndarray
    centre: np.ndarray
    gap: np.ndarray
    dist: np.ndarray
    footprint_share: np.ndarray
    on: np.ndarray
    above: np.ndarray
    flat: np.ndarray
    area: np.ndarray

    @property
    def floor_z(self) -> float:
        return float(self.lo[:, 2].min()) if len(self.ids) else 0.0


def spatial_layout(fragment: Fragment, *, support_tol: float = 0.1, support_sink: float = 0.15) -> SpatialLayout:
    """The :class:`SpatialLayout` of ``fragment``. An object rests on another when its bottom is
    between ``support_sink`` below and ``support_tol`` above the other's top (annotated boxes
    interpenetrate a little)."""
    ids, labels, los, his = [], [], [], []
    for n in fragment.nodes:
        ext = node_extent(n)
        if ext is None:
            continue
        ids.append(n.id)
        labels.append((n.label or "object").strip() or "object")
        los.append(ext[0])
        his.append(ext[1])
    k = len(ids)
    lo = np.asarray(los, dtype=np.float64).reshape(k, 3)
    hi = np.asarray(his, dtype=np.float64).reshape(k, 3)
    centre = (lo + hi) / 2.0
    # per-axis separation, (K, K, 3)
    sep = np.maximum(0.0, np.maximum(lo[:, None, :] - hi[None, :, :], lo[None, :, :] - hi[:, None, :]))
    gap = np.linalg.norm(sep, axis=-1)
    inter_xy = np.clip(np.minimum(hi[:, None, :2], hi[None, :, :2]) - np.maximum(lo[:, None, :2], lo[None, :, :2]), 0.0, None)
    inter_area = inter_xy[..., 0] * inter_xy[..., 1]
    area = np.maximum((hi[:, 0] - lo[:, 0]) * (hi[:, 1] - lo[:, 1]), 1e-9)
    share = inter_area / area[:, None]
    bottom_i, top_j = lo[:, None, 2], hi[None, :, 2]
    on = ((bottom_i >= top_j - support_sink) & (bottom_i <= top_j + support_tol)
          & (share >= 0.5) & (centre[:, None, 2] > centre[None, :, 2]) & (hi[:, None, 2] > hi[None, :, 2]))
    # a flat, wide support (a floor, a rug) is often annotated thick: resting on it means the
    # bottom lies anywhere within its height
    height = hi[:, 2] - lo[:, 2]
    flat = height < 0.25 * np.minimum(hi[:, 0] - lo[:, 0], hi[:, 1] - lo[:, 1])
    on_flat = (flat[None, :] & (bottom_i >= lo[None, :, 2] - support_tol) & (bottom_i <= top_j + support_tol)
               & (share >= 0.5) & (hi[:, None, 2] > top_j + support_tol))
    on |= on_flat
    above = (bottom_i > top_j + support_tol) & (inter_area > 0)
    np.fill_diagonal(on, False)
    np.fill_diagonal(above, False)
    dist = np.linalg.norm(centre[:, None, :2] - centre[None, :, :2], axis=-1)
    return SpatialLayout(ids=tuple(ids), labels=tuple(labels), lo=lo, hi=hi, centre=centre, gap=gap, dist=dist,
                         footprint_share=share, on=on, above=above, flat=flat, area=area)


def between_triples(layout: SpatialLayout, *, candidates: int = 6, max_span: float = 4.0,
                    max_offset: float = 0.3, max_area: float = 3.0, long_side: float = 3.0) -> list[tuple[int, int, int]]:
    """(t, a, b) with a < b: t lies between a and b in the floor plane.

    Each anchor is represented by the point of its footprint nearest to t's centre (so a wall
    counts by its nearby stretch, not its far-away centre). t is between when its centre projects
    into the middle 70 % of the segment joining the two anchor points and lies at most
    ``max_offset`` of the segment's length from it; a and b are among t's ``candidates`` nearest.
    Floors and ceilings (footprint over ``max_area``) take no part; an object with a side over
    ``long_side`` (a wall) is never the target, and at most one of the two anchors.
    """
    out = []
    k = len(layout.ids)
    lo, hi = layout.lo[:, :2], layout.hi[:, :2]
    long_ = (hi - lo).max(axis=1) > long_side if k else np.zeros(0, dtype=bool)
    usable = layout.area <= max_area
    for t in range(k):
        if not usable[t] or long_[t]:
            continue
        c = layout.centre[t, :2]
        near = np.array([int(j) for j in np.argsort(layout.gap[t], kind="stable") if j != t and usable[j]][:candidates])
        if len(near) < 2:
            continue
        ai, bi = np.triu_indices(len(near), k=1)
        a, b = near[ai], near[bi]
        pts = np.clip(c, lo[near], hi[near])  # each anchor's footprint point nearest to t
        pa, pb = pts[ai], pts[bi]
        seg = pb - pa
        length = np.linalg.norm(seg, axis=1)
        rel = c - pa
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.einsum("ij,ij->i", rel, seg) / length**2
            off = np.abs(seg[:, 0] * rel[:, 1] - seg[:, 1] * rel[:, 0]) / length
        ok = ((length >= 0.3) & (length <= max_span) & ~(long_[a] & long_[b])
              & (u > 0.15) & (u < 0.85) & (off <= max_offset * length))
        out.extend((t, int(min(x, y)), int(max(x, y))) for x, y in zip(a[ok], b[ok]))
    return out
