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
import math
from dataclasses import dataclass
from itertools import combinations
from typing import Sequence

import numpy as np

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
#: Spread (radians, weighted std) within which the inlier boxes' yaw differences are trusted.
YAW_AGREEMENT = math.radians(2.0)
#: ICP correspondence distances (metres), coarse to fine.
ICP_SCHEDULE = (0.3, 0.1)
#: Reference points ICP searches (a seeded subsample of the inlier objects' points beyond it).
ICP_MAX_REF_POINTS = 4000


@dataclass(frozen=True)
class NodeGeometry:
    """Per-node geometry of one fragment, in its frame.

    Args:
        centres: float64 (N, 3) box centre, else mean point / vertex; NaN rows without geometry.
        half: float64 (N, 3) half box sizes (zeros without a box).
        yaw: float64 (N,) box yaw (radians; 0 without a box).
        has_box: bool (N,).
        points: per node float32 (n, 3) points or None.
    """

    centres: np.ndarray
    half: np.ndarray
    yaw: np.ndarray
    has_box: np.ndarray
    points: tuple[np.ndarray | None, ...]

    @property
    def placed(self) -> np.ndarray:
        """bool (N,): the node has a position."""
        return np.isfinite(self.centres).all(axis=1)


def node_geometry(fragment: Fragment) -> NodeGeometry:
    """The :class:`NodeGeometry` of every node of ``fragment``."""
    n = len(fragment.nodes)
    centres, half = np.full((n, 3), np.nan), np.zeros((n, 3))
    yaw, has_box = np.zeros(n), np.zeros(n, dtype=bool)
    for i, node in enumerate(fragment.nodes):
        c = node_centroid(node)
        if c is not None:
            centres[i] = c
        if node.box is not None:
            half[i], yaw[i], has_box[i] = node.box.size / 2.0, node.box.yaw, True
    return NodeGeometry(centres, half, yaw, has_box, tuple(node.points for node in fragment.nodes))


def face_residuals(R: np.ndarray, t: np.ndarray, src: NodeGeometry, ref: NodeGeometry,
                   matches: np.ndarray, long_slack: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals of ``matches`` int (M, 2) under H yaw transforms ``R`` (H, 3, 3), ``t`` (H, 3).

    Returns (float64 (H, M) residual metres, float64 (H, M, 3) the per-axis offset, in the
    reference box's axes, that the chosen features leave between the mapped source centre and the
    reference centre (the refit moves the target by it), float64 (H, M) certainty in (0, 1]:
    ``exp(-sum |half-size differences| / CROP_SCALE)``, 1 for two boxes of one size; a face agreement
    of boxes whose sizes differ a lot (walls, floors cropped on both sides) proves little).
    Matches without a box on either side use the centre distance (certainty 1).
    """
    s, r = matches[:, 0], matches[:, 1]
    # Per component on (H, M) arrays (no (H, M, 3, 3) temporaries): this is the inner loop of
    # every hypothesis score.
    ch, sh = R[:, 0, 0][:, None], R[:, 1, 0][:, None]  # (H, 1) cos / sin of each hypothesis' yaw
    p, q = src.centres[s], ref.centres[r]
    dx = ch * p[:, 0] - sh * p[:, 1] + t[:, 0:1] - q[:, 0]  # (H, M): mapped minus reference centre
    dy = sh * p[:, 0] + ch * p[:, 1] + t[:, 1:2] - q[:, 1]
    dz = np.broadcast_to(p[:, 2] + t[:, 2:3] - q[:, 2], dx.shape)
    cr, sr = np.cos(ref.yaw[r]), np.sin(ref.yaw[r])  # (M,)
    local = (cr * dx + sr * dy, -sr * dx + cr * dy, dz)  # in the reference box's axes
    phi = np.arctan2(sh, ch) + (src.yaw[s] - ref.yaw[r])  # (H, M) source box in reference box axes
    c, si = np.abs(np.cos(phi)), np.abs(np.sin(phi))
    hs, hr = src.half[s], ref.half[r]
    half_mapped = (c * hs[:, 0] + si * hs[:, 1], si * hs[:, 0] + c * hs[:, 1], np.broadcast_to(hs[:, 2], c.shape))
    boxed = src.has_box[s] & ref.has_box[r]  # (M,)
    offset, scored, size_gap, slack_sum = [], [], 0.0, 0.0
    for k in range(3):
        lk, hm = local[k], half_mapped[k]
        lo_gap = lk - hm + hr[:, k]  # low faces' disagreement
        hi_gap = lk + hm - hr[:, k]  # high faces'
        # the smallest of the three in absolute value (ties: centre, then low, then high face)
        a_c, a_lo, a_hi = np.abs(lk), np.abs(lo_gap), np.abs(hi_gap)
        off = np.where(a_lo < a_c, lo_gap, lk)
        off = np.where(a_hi < np.minimum(a_c, a_lo), hi_gap, off)
        off = np.where(boxed, off, lk)
        offset.append(off)
        size_gap = size_gap + np.abs(hm - hr[:, k])
        if k < 2 and long_slack and LONG_SHARE > 0:  # long axes: a slack of LONG_SHARE * (extent - LONG_MIN)
            slack = np.where(boxed, LONG_SHARE * np.maximum(2.0 * np.maximum(hm, hr[:, k]) - LONG_MIN, 0.0), 0.0)
            slack_sum = slack_sum + slack
            off = np.sign(off) * np.maximum(np.abs(off) - slack, 0.0)
        scored.append(off)
    certainty = np.where(boxed, np.exp(-(size_gap + slack_sum) / CROP_SCALE), 1.0)
    scored_arr = np.stack(scored, axis=-1)  # (H, M, 3)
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
    """Four hypotheses per boxed candidate: the yaws aligning its boxes' axes, centres on each other."""
    boxed = np.nonzero(src.has_box[matches[:, 0]] & ref.has_box[matches[:, 1]])[0]
    if not len(boxed):
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    s, r = matches[boxed, 0], matches[boxed, 1]
    yaw = (ref.yaw[r] - src.yaw[s])[:, None] + np.arange(4)[None] * (math.pi / 2)  # (B, 4)
    R = _yaw_R(yaw.reshape(-1))
    t = np.repeat(ref.centres[r], 4, axis=0) - np.einsum("hij,hj->hi", R, np.repeat(src.centres[s], 4, axis=0))
    return R, t


def _pair_sets(matches: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """int (H, 2) candidate index pairs whose source nodes and reference nodes both differ."""
    m = len(matches)
    if math.comb(m, 2) <= PAIR_BUDGET:
        sets = np.array(list(combinations(range(m), 2)), dtype=np.int64).reshape(-1, 2)
    else:
        a = rng.integers(0, m, PAIR_BUDGET)
        b = (a + rng.integers(1, m, PAIR_BUDGET)) % m
        sets = np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1)
    ok = (matches[sets[:, 0], 0] != matches[sets[:, 1], 0]) & (matches[sets[:, 0], 1] != matches[sets[:, 1], 1])
    return sets[ok]


def _one_to_one(residuals: np.ndarray, matches: np.ndarray, weights: np.ndarray, thr: float) -> np.ndarray:
    """Ascending indices of the inliers (residual < thr), keeping per source node and per reference
    node only the candidate with the highest gain (ties: the lower index)."""
    gain = weights * np.maximum(0.0, 1.0 - (residuals / thr) ** 2)
    order = np.lexsort((np.arange(len(gain)), -gain))
    used_s, used_r, keep = set(), set(), []
    for i in order:
        if residuals[i] >= thr:
            continue
        s, r = int(matches[i, 0]), int(matches[i, 1])
        if s in used_s or r in used_r:
            continue
        used_s.add(s)
        used_r.add(r)
        keep.append(int(i))
    return np.array(sorted(keep), dtype=np.int64)


def _score(res: np.ndarray, certainty: np.ndarray, matches: np.ndarray, weights: np.ndarray, thr: float) -> np.ndarray:
    """float64 (H,) hypothesis scores: the similarity-weighted truncated-quadratic gains, with each
    source node and each reference node counted once (the smaller of the two sums of per-node best
    gains, a cheap bound of the one-to-one assignment's gain)."""
    gain = weights[None] * certainty * np.maximum(0.0, 1.0 - (res / thr) ** 2)  # (H, M)
    totals = []
    for side in (0, 1):
        _, node = np.unique(matches[:, side], return_inverse=True)
        best = np.zeros((len(res), int(node.max()) + 1))
        np.maximum.at(best, (slice(None), node), gain)
        totals.append(best.sum(axis=1))
    return np.minimum(*totals)


def _best_hypothesis(R: np.ndarray, t: np.ndarray, src: NodeGeometry, ref: NodeGeometry, mt: np.ndarray,
                     w: np.ndarray, thr: float) -> int:
    """Index of the hypothesis with the highest :func:`_score` (ties: the first)."""
    scores = np.zeros(0)
    for lo in range(0, len(R), 2000):  # bounded memory: (chunk, M, 3) arrays per step
        res, _, cert = face_residuals(R[lo:lo + 2000], t[lo:lo + 2000], src, ref, mt)
        scores = np.concatenate([scores, _score(res, cert, mt, w, thr)])
    return int(np.argmax(scores))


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
    rng = np.random.default_rng(config.seed)
    seeds = np.sort(np.argsort(-w, kind="stable")[:HYPOTHESIS_CANDIDATES])  # the strongest candidates
    p, q = src.centres[mt[seeds, 0]], ref.centres[mt[seeds, 1]]
    R1, t1 = _yaw_hypotheses(p, q, _pair_sets(mt[seeds], rng), thr)
    R2, t2 = _box_yaw_hypotheses(src, ref, mt[seeds])
    R, t = np.concatenate([R1, R2]), np.concatenate([t1, t2])
    if not len(R):
        return None
    best = _best_hypothesis(R, t, src, ref, mt, w, thr)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R[best], t[best]
    T, inl = _refit(T, src, ref, mt, w, thr, config)
    if POLISH:
        T2, inl2 = _refit(T, src, ref, mt, w, thr, config, long_slack=False)  # polish on the exact faces
        if len(inl2) >= config.min_inliers:
            T = T2
    if len(inl) < config.min_inliers:
        return None
    if config.icp:
        T = _icp(T, src, ref, mt, w, inl, thr, config)
    res, _, _ = face_residuals(T[None, :3, :3], T[None, :3, 3], src, ref, mt)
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
           config: RegistrationConfig, long_slack: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Least squares on the inliers against face-corrected targets until the inlier set is stable."""
    inl = np.zeros(0, dtype=np.int64)
    for _ in range(10):
        res, offset, cert = face_residuals(T[None, :3, :3], T[None, :3, 3], src, ref, mt, long_slack)
        new = _one_to_one(res[0], mt, w, thr)
        if len(new) < 2:
            return T, new
        stable = np.array_equal(new, inl)
        inl = new
        s, r = mt[inl, 0], mt[inl, 1]
        # Target: where the mapped centre would sit if the chosen features (centre or kept faces)
        # agreed exactly, i.e. the mapped centre minus the remaining offset (back in the frame's
        # axes). Without a box the offset is the whole centre difference: the target is the centre.
        cr, sr = np.cos(ref.yaw[r]), np.sin(ref.yaw[r])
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
         thr: float, config: RegistrationConfig) -> np.ndarray:
    """ICP on the inlier objects' points; kept only when it loses no inlier."""
    pairs = [(src.points[mt[i, 0]], ref.points[mt[i, 1]]) for i in inl]
    pairs = [(a, b) for a, b in pairs if a is not None and b is not None and len(a) and len(b)]
    if not pairs:
        return T
    p_all, q_all = np.concatenate([a for a, _ in pairs]), np.concatenate([b for _, b in pairs])
    if len(q_all) > ICP_MAX_REF_POINTS:
        q_all = q_all[np.sort(np.random.default_rng(config.seed).choice(len(q_all), ICP_MAX_REF_POINTS, replace=False))]
    refined = T
    for distance in ICP_SCHEDULE:
        refined = icp_refine(refined, p_all, q_all, dataclasses.replace(
            config, icp_max_distance=distance, icp_iterations=min(config.icp_iterations, 10),
            icp_max_points=min(config.icp_max_points, 1500)))
    res, _, _ = face_residuals(refined[None, :3, :3], refined[None, :3, 3], src, ref, mt)
    if len(_one_to_one(res[0], mt, w, thr)) < len(inl):
        return T
    # and it must not pull the exact faces (no long-axis slack) apart: their truncated cost may not grow
    cost = []
    for X in (T, refined):
        r, _, _ = face_residuals(X[None, :3, :3], X[None, :3, 3], src, ref, mt[inl], long_slack=False)
        cost.append(float(np.sum(w[inl] * np.minimum((r[0] / thr) ** 2, 1.0))))
    return refined if cost[1] <= cost[0] + 1e-9 else T
