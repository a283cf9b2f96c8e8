"""Yaw + translation registration of candidate node matches that uses the objects' boxes (numpy).

Why not centroids alone: a robot sees an object cut by the edge of what it scanned, so the visible
box of the same chair differs between two fragments and their centres lie up to half the object
apart. A box cut by a half-plane still keeps, along each of its own axes, one face of the full box
(the one through the corner farthest from the cut), and the vertical extent is never cut. So the
residual of a box match under a transform is, per axis of the reference box, the smallest of the
centre, low-face and high-face disagreements (:func:`face_residuals`): zero for whole objects,
zero for cropped ones on their kept faces, and large under a wrong transform.

Hypotheses: every pair of candidates with distinct nodes (all of them when they fit the budget,
else a seeded draw) plus, for every candidate whose two nodes have boxes, the four yaws that align
the two boxes' axes (a box fixes the rotation up to its quarter-turn symmetry). A hypothesis scores
the similarity-weighted truncated-quadratic gain of the best candidate of each source node
(MSAC-like), so three look-alike candidates of one node count once. The winner is refitted on its
inliers with the face-corrected targets, then optionally refined by ICP on the inlier objects' points.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from sgalign_client.fragment import Fragment
from sgalign_client.geometry import node_centroid
from sgalign_server.matching.registration import (
    Registration, RegistrationConfig, _yaw_hypotheses, _yaw_R, fit_rigid, icp_refine,
)

#: Pair hypotheses tried exhaustively up to this many; above it a seeded draw of this many.
PAIR_BUDGET = 1500
#: Hypotheses are drawn from the candidates with the highest weights, at most this many (all
#: candidates still vote in the scoring).
HYPOTHESIS_CANDIDATES = 40
#: Metres of summed half-size difference at which a box match's vote falls to 1/e.
CROP_SCALE = 0.4
#: A box's position along one of its horizontal axes is known only up to LONG_SHARE * (its extent
#: along that axis beyond LONG_MIN metres): walls, floors and long furniture are cut by the edge of
#: what a robot saw, often on both ends, and two such crops can have one size yet lie apart.
LONG_SHARE = 0.6
LONG_MIN = 0.5
POLISH = True
#: A box match's vote certainty per axis: the mean of the two horizontal axes' certainties (each
#: discounting only that axis's half-size difference and long-axis slack) times the vertical one's,
#: so the crop of a wall keeps half a vote for its thin axis, which a crop does not blur. False: one
#: certainty from the summed differences and slacks of all three axes (the earlier score).
PER_AXIS = True
#: Spread (radians, weighted std) within which the inlier boxes' yaw differences are trusted.
YAW_AGREEMENT = math.radians(2.0)
#: ICP correspondence distances (metres), coarse to fine.
ICP_SCHEDULE = (0.3, 0.1)
#: Reference points ICP searches and source points it moves (seeded subsamples of the inlier
#: objects' points beyond them). 2,000 / 600 since session 18 (4,000 / 1,500 before): ICP took 40 %
#: less time per verified pair, and every registration and merge figure of evaluate stayed within
#: a few millimetres (docs/RESULTS.md, section 6).
ICP_MAX_REF_POINTS = 2000
ICP_MAX_SRC_POINTS = 600


@dataclass(frozen=True)
class NodeGeometry:
    """Per-node geometry of one fragment, in its frame.

    Args:
        centres: float64 (N, 3) box centre, else mean point / vertex; NaN rows without geometry.
        half: float64 (N, 3) half box sizes (zeros without a box).
        yaw: float64 (N,) box yaw (radians; 0 without a box).
        has_box: bool (N,): the node's own box, or the box of its points (:func:`node_geometry`).
        points: per node float32 (n, 3) points or None.
    """

    centres: np.ndarray
    half: np.ndarray
    yaw: np.ndarray
    has_box: np.ndarray
    points: tuple[np.ndarray | None, ...]

    @functools.cached_property
    def placed(self) -> np.ndarray:
        """bool (N,): the node has a position (computed once per geometry)."""
        return np.isfinite(self.centres).all(axis=1)


def node_geometry(fragment: Fragment) -> NodeGeometry:
    """The :class:`NodeGeometry` of every node of ``fragment``: its box, or for a node without one
    but with at least :data:`POINTS_BOX_MIN` points the box of its points (:func:`points_box`)."""
    n = len(fragment.nodes)
    centres, half = np.full((n, 3), np.nan), np.zeros((n, 3))
    yaw, has_box = np.zeros(n), np.zeros(n, dtype=bool)
    for i, node in enumerate(fragment.nodes):
        if node.box is not None:
            centres[i], half[i], yaw[i], has_box[i] = node.box.center, node.box.size / 2.0, node.box.yaw, True
            continue
        derived = points_box(node.points) if node.points is not None and len(node.points) >= POINTS_BOX_MIN else None
        if derived is not None:
            centres[i], half[i], yaw[i] = derived
            has_box[i] = True
            continue
        c = node_centroid(node)
        if c is not None:
            centres[i] = c
    return NodeGeometry(centres, half, yaw, has_box, tuple(node.points for node in fragment.nodes))


#: A node without a box but with at least this many points is registered and associated by the
#: box of its points, as a boxed node: the crop of an object's points is the crop of its box.
POINTS_BOX_MIN = 10


def points_box(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(centre float64 (3,), half sizes (3,), yaw) of the gravity-aligned box of least footprint
    area around float (N, 3) points, or None when their footprint has no area.

    The footprint rectangle of least area has a side along an edge of the points' convex hull
    (in the floor plane), so each hull edge's direction is tried (ties: the first); the result
    depends on the points only, not on the frame they are given in (up to the box's quarter-turn
    symmetry, which the registration's hypotheses cover). The vertical extent is the points'."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    xy = p[:, :2]
    try:
        hull = xy[ConvexHull(xy).vertices]
    except (QhullError, ValueError):  # collinear or too few distinct points
        return None
    edge = np.roll(hull, -1, axis=0) - hull
    ang = np.mod(np.arctan2(edge[:, 1], edge[:, 0]), math.pi / 2.0)  # (H,) candidate yaws in [0, pi/2)
    c, si = np.cos(ang)[:, None], np.sin(ang)[:, None]
    u, v = c * hull[:, 0] + si * hull[:, 1], -si * hull[:, 0] + c * hull[:, 1]  # (H, H) hull in each frame
    area = (u.max(axis=1) - u.min(axis=1)) * (v.max(axis=1) - v.min(axis=1))
    k = int(np.argmin(area))
    if not area[k] > 0:
        return None
    lo, hi = np.array([u[k].min(), v[k].min()]), np.array([u[k].max(), v[k].max()])
    mid = (lo + hi) / 2.0
    cy, sy = float(c[k, 0]), float(si[k, 0])
    z_lo, z_hi = float(p[:, 2].min()), float(p[:, 2].max())
    centre = np.array([cy * mid[0] - sy * mid[1], sy * mid[0] + cy * mid[1], (z_lo + z_hi) / 2.0])
    half = np.array([(hi[0] - lo[0]) / 2.0, (hi[1] - lo[1]) / 2.0, (z_hi - z_lo) / 2.0])
    return centre, half, float(ang[k])


def face_residuals(R: np.ndarray, t: np.ndarray, src: NodeGeometry, ref: NodeGeometry,
                   matches: np.ndarray, long_slack: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals of ``matches`` int (M, 2) under H yaw transforms ``R`` (H, 3, 3), ``t`` (H, 3).

    Returns (float64 (H, M) residual metres, float64 (H, M, 3) the per-axis offset, in the
    reference box's axes, that the chosen features leave between the mapped source centre and the
    reference centre (the refit moves the target by it), float64 (H, M) certainty in (0, 1]: with
    ``g_k`` = |half-size difference| (+ the long-axis slack) along axis k,
    ``(exp(-g_x / CROP_SCALE) + exp(-g_y / CROP_SCALE)) / 2 * exp(-g_z / CROP_SCALE)`` (:data:`PER_AXIS`;
    else ``exp(-sum g_k / CROP_SCALE)``), 1 for two boxes of one size; a face agreement along an axis
    where the sizes differ a lot (the long axis of walls, floors cropped on both sides) proves little).
    Matches without a box on either side use the centre distance (certainty 1).
    """
    return _MatchTerms(src, ref, matches).residuals(R, t, long_slack)


class _MatchTerms:
    """The per-match inputs of :func:`face_residuals` for candidate matches int (M, 2), computed
    once per registration; :meth:`residuals` evaluates them densely under H hypotheses and
    :meth:`sparse_gains` on chosen (hypothesis, match) entries only. Both run the one
    elementwise :func:`_face_core`, so they give the same numbers on the same entries."""

    def __init__(self, src: NodeGeometry, ref: NodeGeometry, matches: np.ndarray):
        s, r = matches[:, 0], matches[:, 1]
        self.matches = matches
        self.p, self.q = src.centres[s], ref.centres[r]
        self.cr, self.sr = np.cos(ref.yaw[r]), np.sin(ref.yaw[r])  # (M,)
        self.dyaw = src.yaw[s] - ref.yaw[r]
        self.hs, self.hr = src.half[s], ref.half[r]
        self.boxed = src.has_box[s] & ref.has_box[r]  # (M,)

    def columns(self, m: np.ndarray | slice = slice(None)) -> tuple:
        p, q = self.p[m], self.q[m]
        return (p[..., 0], p[..., 1], p[..., 2], q[..., 0], q[..., 1], q[..., 2], self.cr[m], self.sr[m],
                self.dyaw[m], self.hs[m], self.hr[m], self.boxed[m])

    def residuals(self, R: np.ndarray, t: np.ndarray, long_slack: bool = True, offsets: bool = True):
        ch, sh = R[:, 0, 0][:, None], R[:, 1, 0][:, None]  # (H, 1) cos / sin of each hypothesis' yaw
        return _face_core(ch, sh, np.arctan2(sh, ch), t[:, 0:1], t[:, 1:2], t[:, 2:3], *self.columns(),
                          long_slack, offsets)

    def sparse_gains(self, R: np.ndarray, t: np.ndarray, hh: np.ndarray, mm: np.ndarray, w: np.ndarray,
                     thr: float) -> np.ndarray:
        """float64 (K,) :func:`_score` gains of the entries (``hh[k]``, ``mm[k]``) (long-axis slack on)."""
        ch, sh = R[:, 0, 0], R[:, 1, 0]
        ang = np.arctan2(sh, ch)
        res, _, cert = _face_core(ch[hh], sh[hh], ang[hh], t[hh, 0], t[hh, 1], t[hh, 2], *self.columns(mm),
                                  True, False)
        return w[mm] * cert * np.maximum(0.0, 1.0 - (res / thr) ** 2)


def _face_core(ch, sh, ang, tx, ty, tz, px, py, pz, qx, qy, qz, cr, sr, dyaw, hs, hr, boxed,
               long_slack: bool, offsets: bool) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """:func:`face_residuals` on arrays that broadcast to the output's shape: per hypothesis the
    yaw's cos, sin and angle and the translation, per match the centres, the reference yaw's
    cos / sin, the yaw difference, the half sizes (..., 3) and whether both have boxes. The
    (..., 3) offsets only when ``offsets`` (the scoring needs none)."""
    # Per axis on arrays of the output's shape (no (H, M, 3, 3) temporaries): this is the inner
    # loop of every hypothesis score.
    dx = ch * px - sh * py + tx - qx  # mapped minus reference centre
    dy = sh * px + ch * py + ty - qy
    local = (cr * dx + sr * dy, -sr * dx + cr * dy, pz + tz - qz)  # in the reference box's axes
    phi = ang + dyaw  # source box in reference box axes
    c, si = np.abs(np.cos(phi)), np.abs(np.sin(phi))
    hs0, hs1 = hs[..., 0], hs[..., 1]
    half_mapped = (c * hs0 + si * hs1, si * hs0 + c * hs1, hs[..., 2])
    scored, gaps = [], []  # per axis: the offset left, |half-size difference| + slack
    for k in range(3):
        lk, hm, hr_k = local[k], half_mapped[k], hr[..., k]
        lo_gap = lk - hm + hr_k  # low faces' disagreement
        hi_gap = lk + hm - hr_k  # high faces'
        # the smallest of the three in absolute value (ties: centre, then low, then high face)
        a_c, a_lo, a_hi = np.abs(lk), np.abs(lo_gap), np.abs(hi_gap)
        off = np.where(a_lo < a_c, lo_gap, lk)
        off = np.where(a_hi < np.minimum(a_c, a_lo), hi_gap, off)
        off = np.where(boxed, off, lk)
        gap = np.abs(hm - hr_k)
        if k < 2 and long_slack and LONG_SHARE > 0:  # long axes: a slack of LONG_SHARE * (extent - LONG_MIN)
            slack = np.where(boxed, LONG_SHARE * np.maximum(2.0 * np.maximum(hm, hr_k) - LONG_MIN, 0.0), 0.0)
            gap = gap + slack
            off = np.sign(off) * np.maximum(np.abs(off) - slack, 0.0)
        gaps.append(gap)
        scored.append(off)
    if PER_AXIS:
        certainty = np.where(boxed, 0.5 * (np.exp(-gaps[0] / CROP_SCALE) + np.exp(-gaps[1] / CROP_SCALE))
                             * np.exp(-gaps[2] / CROP_SCALE), 1.0)
    else:
        certainty = np.where(boxed, np.exp(-(gaps[0] + gaps[1] + gaps[2]) / CROP_SCALE), 1.0)
    scored_arr = np.stack(scored, axis=-1) if offsets else None  # (all three have the output's shape)
    return np.sqrt(scored[0] ** 2 + scored[1] ** 2 + scored[2] ** 2), scored_arr, certainty


def box_overlap(T: np.ndarray, src: NodeGeometry, ref: NodeGeometry, pairs: np.ndarray) -> np.ndarray:
    """float64 (M,) intersection over the smaller volume of the boxes of node pairs int (M, 2)
    ``[source, reference]`` under the yaw transform ``T`` (4, 4) reference-from-source.

    The mapped source box is taken as its bounding box in the reference box's axes (exact when the
    two yaws differ by a multiple of a quarter turn, a slight overestimate otherwise). Two crops of
    one object overlap where both robots saw it; two distinct objects hardly interpenetrate.
    Pairs without a box on either side give 0."""
    s, r = pairs[:, 0], pairs[:, 1]
    if not len(pairs):
        return np.zeros(0)
    yaw_t = math.atan2(T[1, 0], T[0, 0])
    d = src.centres[s] @ T[:3, :3].T + T[:3, 3] - ref.centres[r]  # (M, 3)
    cr, sr = np.cos(ref.yaw[r]), np.sin(ref.yaw[r])
    local = np.stack([cr * d[:, 0] + sr * d[:, 1], -sr * d[:, 0] + cr * d[:, 1], d[:, 2]], axis=1)
    phi = yaw_t + src.yaw[s] - ref.yaw[r]
    c, si = np.abs(np.cos(phi)), np.abs(np.sin(phi))
    hs, hr = src.half[s], ref.half[r]
    hm = np.stack([c * hs[:, 0] + si * hs[:, 1], si * hs[:, 0] + c * hs[:, 1], hs[:, 2]], axis=1)
    inter = np.clip(np.minimum(local + hm, hr) - np.maximum(local - hm, -hr), 0.0, None).prod(axis=1)
    smaller = np.minimum((2 * hs).prod(axis=1), (2 * hr).prod(axis=1))
    out = np.where(smaller > 0, inter / np.maximum(smaller, 1e-12), 0.0)
    return np.where(src.has_box[s] & ref.has_box[r], np.nan_to_num(out), 0.0)


def _box_yaw_hypotheses(src: NodeGeometry, ref: NodeGeometry, matches: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Four hypotheses per boxed candidate: the yaws aligning its boxes' axes, centres on each
    other; with ``FACE_HYPOTHESES`` also, along each horizontal axis whose two extents differ,
    the low faces or the high faces on each other instead (a crop keeps one face of the whole
    box: two crops of one wall or floor share a face, not a centre)."""
    boxed = np.nonzero(src.has_box[matches[:, 0]] & ref.has_box[matches[:, 1]])[0]
    if not len(boxed):
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    s, r = matches[boxed, 0], matches[boxed, 1]
    yaw = (ref.yaw[r] - src.yaw[s])[:, None] + np.arange(4)[None] * (math.pi / 2)  # (B, 4)
    R = _yaw_R(yaw.reshape(-1))
    t = np.repeat(ref.centres[r], 4, axis=0) - np.einsum("hij,hj->hi", R, np.repeat(src.centres[s], 4, axis=0))
    if not FACE_HYPOTHESES:
        return R, t
    # the mapped source half sizes in the reference box's axes: swapped on odd quarter turns
    hs, hr = np.repeat(src.half[s], 4, axis=0), np.repeat(ref.half[r], 4, axis=0)
    odd = np.tile(np.arange(4) % 2 == 1, len(boxed))
    hm = np.where(odd[:, None], hs[:, [1, 0, 2]], hs)
    gap = hr - hm  # (4B, 3): where the mapped centre sits, in reference box axes, when the high faces meet
    ry = np.repeat(ref.yaw[r], 4)
    cr, sr = np.cos(ry), np.sin(ry)
    Rs, ts = [R], [t]
    for ox in (-1, 0, 1):
        for oy in (-1, 0, 1):
            if ox == oy == 0:
                continue
            use = ((ox == 0) | (np.abs(gap[:, 0]) > FACE_MIN_GAP)) & ((oy == 0) | (np.abs(gap[:, 1]) > FACE_MIN_GAP))
            lx, ly = ox * gap[use, 0], oy * gap[use, 1]
            shift = np.stack([cr[use] * lx - sr[use] * ly, sr[use] * lx + cr[use] * ly, np.zeros(int(use.sum()))], axis=1)
            Rs.append(R[use])
            ts.append(t[use] + shift)
    return np.concatenate(Rs), np.concatenate(ts)


#: Also hypothesise face-on-face placements of boxed candidates (see :func:`_box_yaw_hypotheses`).
FACE_HYPOTHESES = True
#: Metres two extents must differ by for their face placements to differ from the centre one.
FACE_MIN_GAP = 0.05


def _pair_sets(matches: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """int (H, 2) candidate index pairs whose source nodes and reference nodes both differ."""
    m = len(matches)
    if math.comb(m, 2) <= PAIR_BUDGET:
        sets = np.stack(np.triu_indices(m, 1), axis=1).astype(np.int64)  # the order of itertools.combinations
    else:
        a = rng.integers(0, m, PAIR_BUDGET)
        b = (a + rng.integers(1, m, PAIR_BUDGET)) % m
        sets = np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1)
    ok = (matches[sets[:, 0], 0] != matches[sets[:, 1], 0]) & (matches[sets[:, 0], 1] != matches[sets[:, 1], 1])
    return sets[ok]


def _one_to_one(residuals: np.ndarray, matches: np.ndarray, weights: np.ndarray, thr: float) -> np.ndarray:
    """Ascending indices of the inliers (residual < thr), keeping per source node and per reference
    node only the candidate with the highest gain (ties: the lower index)."""
    cand = np.nonzero(residuals < thr)[0]  # the others are never kept (and sort after these)
    gain = weights[cand] * np.maximum(0.0, 1.0 - (residuals[cand] / thr) ** 2)
    used_s, used_r, keep = set(), set(), []
    for i in cand[np.lexsort((cand, -gain))].tolist():
        s, r = int(matches[i, 0]), int(matches[i, 1])
        if s in used_s or r in used_r:
            continue
        used_s.add(s)
        used_r.add(r)
        keep.append(i)
    return np.array(sorted(keep), dtype=np.int64)


def _node_groups(matches: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per side (source, reference): slots of candidate indices, slot ``j`` holding each node's
    ``j``-th candidate (nodes ascending; ``len(matches)`` where a node has fewer), so a per-node
    maximum is a few gathers of a gain matrix padded with one zero column."""
    out = []
    for side in (0, 1):
        order = np.argsort(matches[:, side], kind="stable")
        nodes = matches[order, side]
        starts = np.flatnonzero(np.r_[True, nodes[1:] != nodes[:-1]])
        counts = np.diff(np.r_[starts, len(nodes)])
        slots = []
        for j in range(int(counts.max())):
            idx = np.full(len(starts), len(matches), dtype=np.int64)
            has = counts > j
            idx[has] = order[starts[has] + j]
            slots.append(idx)
        out.append(slots)
    return out[0], out[1]


def _grouped_score(padded: np.ndarray, groups) -> np.ndarray:
    """float64 (H,): the smaller of the two sums of per-node best gains of ``padded`` (H, M + 1)
    (gains >= 0 and a last column of zeros)."""
    totals = []
    for slots in groups:
        best = padded[:, slots[0]]
        for idx in slots[1:]:
            np.maximum(best, padded[:, idx], out=best)
        totals.append(np.ascontiguousarray(best).sum(axis=1))  # row sums in memory order (as numpy sums rows)
    return np.minimum(*totals)


def _score(res: np.ndarray, certainty: np.ndarray, matches: np.ndarray, weights: np.ndarray, thr: float) -> np.ndarray:
    """float64 (H,) hypothesis scores: the similarity-weighted truncated-quadratic gains, with each
    source node and each reference node counted once (the smaller of the two sums of per-node best
    gains, a cheap bound of the one-to-one assignment's gain)."""
    padded = np.zeros((len(res), len(matches) + 1))
    padded[:, :-1] = weights[None] * certainty * np.maximum(0.0, 1.0 - (res / thr) ** 2)
    return _grouped_score(padded, _node_groups(matches))


def _score_bounds(R: np.ndarray, t: np.ndarray, terms: _MatchTerms, mt: np.ndarray, w: np.ndarray, thr: float,
                  groups) -> tuple[np.ndarray, np.ndarray]:
    """(float64 (H,) upper bounds of the :func:`_score` of each hypothesis, bool (H, M) the
    entries whose residual may be below ``thr``), from centre distances.

    Whatever features :func:`face_residuals` picks, a box match's horizontal residual is at least
    the centres' horizontal distance less sqrt(2) * (the largest half-size difference any yaw can
    give + the largest long-axis slack), and its vertical one the height gap less the half-height
    difference; its certainty is at most that of the smallest size gap and slack any yaw can give
    (the mapped half sizes lie between the smaller half size and the half diagonal). No
    trigonometry per (hypothesis, match): a fraction of the exact score's work."""
    hs, hr, boxed = terms.hs, terms.hr, terms.boxed
    lo_h, hi_h = np.minimum(hs[:, 0], hs[:, 1]), np.hypot(hs[:, 0], hs[:, 1])  # mapped half sizes lie in between
    big = np.maximum(hi_h, np.maximum(hr[:, 0], hr[:, 1]))
    slack_max = LONG_SHARE * np.maximum(2.0 * big - LONG_MIN, 0.0) if LONG_SHARE > 0 else 0.0
    reach = np.where(boxed, math.sqrt(2.0) * (big + slack_max), 0.0) + _BOUND_SLACK  # (M,), with a rounding margin
    z_gap = np.where(boxed, np.abs(hs[:, 2] - hr[:, 2]), 0.0) + _BOUND_SLACK
    z_min = np.where(boxed, np.abs(hs[:, 2] - hr[:, 2]), 0.0)  # the smallest size gap + slack any yaw gives
    axis_min = []
    for k in range(2):
        g = np.maximum(0.0, np.maximum(lo_h - hr[:, k], hr[:, k] - hi_h))
        if LONG_SHARE > 0:
            g = g + LONG_SHARE * np.maximum(2.0 * np.maximum(lo_h, hr[:, k]) - LONG_MIN, 0.0)
        axis_min.append(g)
    if PER_AXIS:
        cert_max = (0.5 * (np.exp(-axis_min[0] / CROP_SCALE) + np.exp(-axis_min[1] / CROP_SCALE))
                    * np.exp(-z_min / CROP_SCALE))
    else:
        cert_max = np.exp(-(z_min + axis_min[0] + axis_min[1]) / CROP_SCALE)
    wc = (w * np.where(boxed, cert_max, 1.0)).astype(np.float32)
    # float32 (a bound, with margins far above its rounding): half the memory traffic
    f = np.float32
    ch, sh = R[:, 0, 0, None].astype(f), R[:, 1, 0, None].astype(f)
    p, q = terms.p.astype(f), terms.q.astype(f)
    dx = ch * p[:, 0] - sh * p[:, 1] + (t[:, 0:1].astype(f) - q[:, 0])
    dy = sh * p[:, 0] + ch * p[:, 1] + (t[:, 1:2].astype(f) - q[:, 1])
    lb_h = np.maximum(np.sqrt(dx * dx + dy * dy) - reach.astype(f), f(0))
    lb_z = np.maximum(np.abs(t[:, 2:3].astype(f) + (p[:, 2] - q[:, 2])) - z_gap.astype(f), f(0))
    ratio = (lb_h * lb_h + lb_z * lb_z) * f(1.0 / (thr * thr))
    padded = np.zeros((len(R), len(mt) + 1), dtype=f)
    np.multiply(wc, np.maximum(f(0), f(1) - ratio), out=padded[:, :-1])
    return _grouped_score(padded, groups).astype(np.float64), ratio < f(1)


#: Metres a bound's distances are lowered by, far above the float32 rounding of room coordinates.
_BOUND_SLACK = 1e-4
#: Relative and absolute margins by which a bound must fall below the best exact score to skip a
#: hypothesis (the bound and the score round differently; these are far above any rounding).
_BOUND_MARGIN = (1e-4, 1e-6)


def _best_hypothesis(R: np.ndarray, t: np.ndarray, src: NodeGeometry, ref: NodeGeometry, mt: np.ndarray,
                     w: np.ndarray, thr: float, terms: _MatchTerms | None = None) -> int:
    """Index of the hypothesis with the highest :func:`_score` (ties: the first), the one scoring
    every hypothesis on every candidate gives, to the bit.

    Identical hypotheses are scored once. Branch and bound: the others are scored exactly in the
    order of their :func:`_score_bounds` (highest first, in growing batches) until no bound left
    can reach the best score, and only on the (hypothesis, match) entries the bound leaves (the
    others gain 0)."""
    terms = terms if terms is not None else _MatchTerms(src, ref, mt)
    groups = _node_groups(mt)
    first = _distinct_hypotheses(R, t)
    R, t = R[first], t[first]
    bound, near = _score_bounds(R, t, terms, mt, w, thr, groups)
    order = np.lexsort((np.arange(len(bound)), -bound))
    best_i, best_s, lo, size = -1, -np.inf, 0, 32
    while lo < len(order):
        if best_i >= 0 and bound[order[lo]] * (1.0 + _BOUND_MARGIN[0]) + _BOUND_MARGIN[1] < best_s:
            break  # every hypothesis left scores below the best one
        idx = order[lo:lo + size]
        hh, mm = np.nonzero(near[idx])
        gain = np.zeros((len(idx), len(mt) + 1))
        gain[hh, mm] = terms.sparse_gains(R[idx], t[idx], hh, mm, w, thr)
        sc = _grouped_score(gain, groups)
        top = float(sc.max())
        i = int(idx[sc == top].min())
        if top > best_s or (top == best_s and i < best_i):
            best_i, best_s = i, top
        lo, size = lo + size, min(2 * size, 2000)
    return int(first[best_i])


def _distinct_hypotheses(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Ascending indices of the first of each group of identical hypotheses (the same yaw cosine,
    sine and translation, to the bit, so the same score): every pair of true matches of two
    copies of one room gives the same transform, often to the last bit."""
    key = np.column_stack([R[:, 0, 0], R[:, 1, 0], t])
    order = np.lexsort((np.arange(len(key)), *key.T[::-1]))  # by key, then index
    k = key[order]
    return np.sort(order[np.r_[True, (k[1:] != k[:-1]).any(axis=1)]])


def register_boxes(src: NodeGeometry, ref: NodeGeometry, matches: np.ndarray | Sequence[Sequence[int]],
                   weights: np.ndarray | None = None,
                   config: RegistrationConfig = RegistrationConfig()) -> Registration | None:
    """Register candidate matches int (M, 2) ``[source node, reference node]`` (several candidates
    per node allowed) with the face-aware residual; yaw + translation only.

    ``weights`` float (M,) > 0 (the similarities) weigh the consensus and the refit. Returns a
    :class:`~sgalign_server.matching.registration.Registration` whose ``inliers`` index
    ``matches`` (one per source and per reference node), or None when fewer than
    ``config.min_inliers`` candidates agree on one transform.
    """
    if config.mode != "yaw":
        raise ValueError(f"register_boxes handles mode 'yaw' only, got {config.mode!r}")
    all_m = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
    keep_idx = np.nonzero(src.placed[all_m[:, 0]] & ref.placed[all_m[:, 1]])[0]  # candidates with positions
    mt = all_m[keep_idx]
    w_all = np.ones(len(all_m)) if weights is None else np.maximum(np.asarray(weights, dtype=np.float64).reshape(-1), 1e-3)
    w = w_all[keep_idx]
    thr = float(config.inlier_threshold)
    if not len(mt) or len(np.unique(mt[:, 0])) < config.min_inliers:
        return None
    R, t = candidate_hypotheses(src, ref, mt, w, config)
    if not len(R):
        return None
    terms = _MatchTerms(src, ref, mt)
    best = _best_hypothesis(R, t, src, ref, mt, w, thr, terms)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R[best], t[best]
    return finish_hypothesis(T, src, ref, all_m, keep_idx, w, config, terms)


def candidate_hypotheses(src: NodeGeometry, ref: NodeGeometry, mt: np.ndarray, w: np.ndarray,
                         config: RegistrationConfig) -> tuple[np.ndarray, np.ndarray]:
    """The search's yaw hypotheses R (H, 3, 3), t (H, 3) from the strongest placed candidates ``mt``
    (M, 2) with weights ``w`` (M,): centroid pairs and single-box alignments."""
    rng = np.random.default_rng(config.seed)
    seeds = np.sort(np.argsort(-w, kind="stable")[:HYPOTHESIS_CANDIDATES])  # the strongest candidates
    p, q = src.centres[mt[seeds, 0]], ref.centres[mt[seeds, 1]]
    R1, t1 = _yaw_hypotheses(p, q, _pair_sets(mt[seeds], rng), float(config.inlier_threshold))
    R2, t2 = _box_yaw_hypotheses(src, ref, mt[seeds])
    return np.concatenate([R1, R2]), np.concatenate([t1, t2])


def finish_hypothesis(T: np.ndarray, src: NodeGeometry, ref: NodeGeometry, all_m: np.ndarray,
                      keep_idx: np.ndarray, w: np.ndarray, config: RegistrationConfig,
                      terms: _MatchTerms) -> Registration | None:
    """One hypothesis T (4, 4) made a Registration as the search makes its winner: refit, polish,
    ICP when configured, one-to-one inliers, RMSE and confidence; None below ``min_inliers``.
    ``keep_idx`` are the rows of ``all_m`` with positions (``terms``' matches, weights ``w``)."""
    mt, thr = all_m[keep_idx], float(config.inlier_threshold)
    T, inl = _refit(T, src, ref, mt, w, thr, config, terms=terms)
    if POLISH:
        T2, inl2 = _refit(T, src, ref, mt, w, thr, config, long_slack=False, terms=terms)  # polish on the exact faces
        if len(inl2) >= config.min_inliers:
            T = T2
    if len(inl) < config.min_inliers:
        return None
    if config.icp:
        T = _icp(T, src, ref, mt, w, inl, thr, config, terms)
    res, _, _ = terms.residuals(T[None, :3, :3], T[None, :3, 3], offsets=False)
    inl = _one_to_one(res[0], mt, w, thr)
    if len(inl) < config.min_inliers:
        return None
    residuals = np.full(len(all_m), np.inf)
    residuals[keep_idx] = res[0]
    inliers = keep_idx[inl]
    rmse = float(np.sqrt(np.mean(res[0][inl] ** 2)))
    n_src = len(np.unique(mt[:, 0]))
    confidence = (len(inl) / n_src) * (1.0 - 2.0 ** -(len(inl) - 2))
    T = T.copy()
    for arr in (T, inliers, residuals):
        arr.setflags(write=False)
    return Registration(T=T, inliers=inliers, rmse=rmse, residuals=residuals, confidence=float(confidence))


def _refit(T: np.ndarray, src: NodeGeometry, ref: NodeGeometry, mt: np.ndarray, w: np.ndarray, thr: float,
           config: RegistrationConfig, long_slack: bool = True,
           terms: _MatchTerms | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Least squares on the inliers against face-corrected targets until the inlier set is stable."""
    terms = terms if terms is not None else _MatchTerms(src, ref, mt)
    inl = np.zeros(0, dtype=np.int64)
    for _ in range(10):
        res, offset, cert = terms.residuals(T[None, :3, :3], T[None, :3, 3], long_slack)
        new = _one_to_one(res[0], mt, w, thr)
        if len(new) < 2:
            return T, new
        stable = np.array_equal(new, inl)
        inl = new
        s, r = mt[inl, 0], mt[inl, 1]
        # Target: where the mapped centre would sit if the chosen features (centre or kept faces)
        # agreed exactly, i.e. the mapped centre minus the remaining offset (back in the frame's
        # axes). Without a box the offset is the whole centre difference: the target is the centre.
        cr, sr = terms.cr[inl], terms.sr[inl]
        off = offset[0, inl]
        off_frame = np.stack([cr * off[:, 0] - sr * off[:, 1], sr * off[:, 0] + cr * off[:, 1], off[:, 2]], axis=1)
        mapped = src.centres[s] @ T[:3, :3].T + T[:3, 3]
        weight = w[inl] * cert[0, inl] / (1.0 + (res[0, inl] / (config.irls_scale * thr)) ** 2)
        new_T = _with_box_yaw(fit_rigid(src.centres[s], mapped - off_frame, weight, "yaw"), src, ref, s, r,
                              weight, src.centres[s], mapped - off_frame)
        step = float(np.abs(new_T - T).max())
        T = new_T
        if stable and step < 1e-6:
            break
    return T, inl


def _with_box_yaw(T: np.ndarray, src: NodeGeometry, ref: NodeGeometry, s: np.ndarray, r: np.ndarray,
                  weight: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """``T`` with its yaw replaced by the boxes' when the inlier boxes agree on it.

    Each boxed inlier pair says the rotation is its yaw difference up to a quarter turn; when
    those readings (taken nearest to ``T``'s yaw) agree within ``YAW_AGREEMENT`` they fix the yaw
    far better than centres spread over a few metres, and the translation is refitted under it."""
    boxed = src.has_box[s] & ref.has_box[r]
    if boxed.sum() < 2:
        return T
    yaw_T = math.atan2(T[1, 0], T[0, 0])
    quarter = math.pi / 2
    d = (ref.yaw[r[boxed]] - src.yaw[s[boxed]] - yaw_T + quarter / 2) % quarter - quarter / 2  # (B,)
    w = weight[boxed] / weight[boxed].sum()
    mean = float(w @ d)
    if math.sqrt(float(w @ (d - mean) ** 2)) > YAW_AGREEMENT:
        return T
    R = _yaw_R(yaw_T + mean)
    wn = weight / weight.sum()
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = wn @ (q - p @ R.T)
    return out


def _icp(T: np.ndarray, src: NodeGeometry, ref: NodeGeometry, mt: np.ndarray, w: np.ndarray, inl: np.ndarray,
         thr: float, config: RegistrationConfig, terms: _MatchTerms | None = None) -> np.ndarray:
    """ICP on the inlier objects' points; kept only when it loses no inlier."""
    pairs = [(src.points[mt[i, 0]], ref.points[mt[i, 1]]) for i in inl]
    pairs = [(a, b) for a, b in pairs if a is not None and b is not None and len(a) and len(b)]
    if not pairs:
        return T
    p_all, q_all = np.concatenate([a for a, _ in pairs]), np.concatenate([b for _, b in pairs])
    if len(q_all) > ICP_MAX_REF_POINTS:
        q_all = q_all[np.sort(np.random.default_rng(config.seed).choice(len(q_all), ICP_MAX_REF_POINTS, replace=False))]
    budget = dataclasses.replace(config, icp_iterations=min(config.icp_iterations, 10),
                                 icp_max_points=min(config.icp_max_points, ICP_MAX_SRC_POINTS))
    refined = icp_refine(T, p_all, q_all, budget, distances=ICP_SCHEDULE)  # one k-d tree and one subsample for the whole schedule
    terms = terms if terms is not None else _MatchTerms(src, ref, mt)
    res, _, _ = terms.residuals(refined[None, :3, :3], refined[None, :3, 3], offsets=False)
    if len(_one_to_one(res[0], mt, w, thr)) < len(inl):
        return T
    # and it must not pull the exact faces (no long-axis slack) apart: their truncated cost may not grow
    cost = []
    for X in (T, refined):
        r, _, _ = terms.residuals(X[None, :3, :3], X[None, :3, 3], long_slack=False, offsets=False)
        cost.append(float(np.sum(w[inl] * np.minimum((r[0, inl] / thr) ** 2, 1.0))))
    return refined if cost[1] <= cost[0] + 1e-9 else T
