"""Robust rigid registration of two fragments from candidate node matches (numpy + scipy).

The pipeline (issue 5, "Registration and verification"):

1. RANSAC over the matched objects' centroids. By default the transform is a yaw (rotation about
   +z, gravity) plus a 3D translation, whose minimal set is 2 matches; ``mode="se3"`` estimates a
   full rotation from 3-match minimal sets (Kabsch). Hypotheses are scored MSAC-style (sum of
   squared residuals truncated at the inlier threshold), so equal inlier counts are broken by fit.
   When the number of possible minimal sets is at most ``max_iterations`` every one is tried
   (exhaustive, independent of the seed); otherwise they are drawn with ``numpy.random.default_rng(seed)``.
2. A least-squares refit on the inliers, repeated until the inlier set stops changing.
3. Optionally ICP on the points of the inlier objects, when both sides carry point clouds
   (point-to-point, nearest neighbours via ``scipy.spatial.cKDTree``, same motion model).

Transforms are float64 (4, 4), ``T_ref_from_src``: ``x_ref = T[:3, :3] @ x_src + T[:3, 3]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import combinations
from typing import Literal, Sequence

import numpy as np
from scipy.spatial import cKDTree

Mode = Literal["yaw", "se3"]
_MIN_SET = {"yaw": 2, "se3": 3}


@dataclass(frozen=True)
class RegistrationConfig:
    """Knobs of :func:`register_matches`; the defaults suit rooms measured in metres."""

    mode: Mode = "yaw"  # "yaw": rotation about +z + translation; "se3": any rotation
    inlier_threshold: float = 0.2  # metres between a mapped source centroid and its match
    max_iterations: int = 500  # minimal sets tried (all of them when there are fewer)
    min_inliers: int = 3  # fewer inliers than this: no registration
    irls_iterations: int = 10  # robust (Cauchy) refit on the inliers; 0 = plain least squares
    irls_scale: float = 0.25  # Cauchy scale as a share of the inlier threshold
    icp: bool = True  # refine on the inlier objects' points when both sides have them
    icp_iterations: int = 20
    icp_max_distance: float = 0.1  # metres; farther nearest neighbours are not paired
    icp_max_points: int = 3000  # source points used by ICP (deterministic subsample)
    seed: int = 0


@dataclass(frozen=True)
class Registration:
    """The result of registering candidate matches.

    Args:
        T: float64 (4, 4) reference-from-source transform.
        inliers: int64 (K,) indices into the matches consistent with ``T``, ascending.
        rmse: root mean square residual of the inliers (metres).
        residuals: float64 (M,) distance of every match's mapped source centroid to its reference
            centroid under ``T`` (metres).
        confidence: in [0, 1]: the inlier share times ``1 - 2**-(K - minimal set)``, so a
            transform supported by nothing beyond its minimal set scores 0.
    """

    T: np.ndarray
    inliers: np.ndarray
    rmse: float
    residuals: np.ndarray
    confidence: float


# -- least-squares fits -----------------------------------------------------------------------
def _yaw_R(yaw: np.ndarray | float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros(np.shape(yaw) + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def fit_rigid(src: np.ndarray, ref: np.ndarray, weights: np.ndarray | None = None, mode: Mode = "yaw") -> np.ndarray:
    """Weighted least-squares transform mapping ``src`` (N, 3) onto ``ref`` (N, 3): float64 (4, 4).

    ``yaw``: closed form for the angle about +z (needs N >= 2 points not stacked vertically);
    ``se3``: Kabsch with the reflection fixed (needs N >= 3 non-collinear points).
    """
    p = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(ref, dtype=np.float64).reshape(-1, 3)
    if p.shape != q.shape or not len(p):
        raise ValueError(f"need matching non-empty point sets, got {p.shape} and {q.shape}")
    w = np.ones(len(p)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    w = w / w.sum()
    p_mean, q_mean = w @ p, w @ q
    P, Q = p - p_mean, q - q_mean
    if mode == "yaw":
        num = np.sum(w * (P[:, 0] * Q[:, 1] - P[:, 1] * Q[:, 0]))
        den = np.sum(w * (P[:, 0] * Q[:, 0] + P[:, 1] * Q[:, 1]))
        R = _yaw_R(math.atan2(num, den))
    elif mode == "se3":
        H = (P * w[:, None]).T @ Q  # (3, 3)
        U, _, Vt = np.linalg.svd(H)
        d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
        R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    else:
        raise ValueError(f"mode must be 'yaw' or 'se3', got {mode!r}")
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = q_mean - R @ p_mean
    return T


def _residuals(T: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    return np.linalg.norm(p @ T[:3, :3].T + T[:3, 3] - q, axis=1)


# -- RANSAC hypotheses ------------------------------------------------------------------------
def _minimal_sets(m: int, k: int, max_iterations: int, rng: np.random.Generator) -> np.ndarray:
    """int (H, k) index sets: all combinations when they fit the budget, else random distinct draws."""
    if math.comb(m, k) <= max_iterations:
        return np.array(list(combinations(range(m), k)), dtype=np.int64).reshape(-1, k)
    keys = rng.random((max_iterations, m))
    return np.argsort(keys, axis=1)[:, :k]  # k distinct indices per row


def _yaw_hypotheses(p: np.ndarray, q: np.ndarray, sets: np.ndarray, thr: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (H, 3, 3) and translations (H, 3) from 2-match sets; degenerate sets dropped."""
    a, b = sets[:, 0], sets[:, 1]
    dp, dq = p[b] - p[a], q[b] - q[a]  # (H, 3)
    lp, lq = np.linalg.norm(dp[:, :2], axis=1), np.linalg.norm(dq[:, :2], axis=1)
    ok = (lp > 0.05) & (np.abs(lp - lq) < 2 * thr) & (np.abs(dp[:, 2] - dq[:, 2]) < 2 * thr)
    yaw = np.arctan2(dq[ok, 1], dq[ok, 0]) - np.arctan2(dp[ok, 1], dp[ok, 0])
    R = _yaw_R(yaw)  # (H', 3, 3)
    pm, qm = (p[a[ok]] + p[b[ok]]) / 2, (q[a[ok]] + q[b[ok]]) / 2
    t = qm - np.einsum("hij,hj->hi", R, pm)
    return R, t


def _se3_hypotheses(p: np.ndarray, q: np.ndarray, sets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (H, 3, 3) and translations (H, 3) from 3-match sets by batched Kabsch."""
    P, Q = p[sets], q[sets]  # (H, 3, 3): set member, xyz
    area = np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1)
    P, Q = P[area > 1e-3], Q[area > 1e-3]
    pm, qm = P.mean(axis=1), Q.mean(axis=1)  # (H, 3)
    H = np.einsum("hki,hkj->hij", P - pm[:, None], Q - qm[:, None])
    U, _, Vt = np.linalg.svd(H)
    V, Ut = np.swapaxes(Vt, 1, 2), np.swapaxes(U, 1, 2)
    d = np.sign(np.linalg.det(V @ Ut))
    d[d == 0] = 1.0
    D = np.zeros_like(H)
    D[:, 0, 0], D[:, 1, 1], D[:, 2, 2] = 1.0, 1.0, d
    R = V @ D @ Ut
    t = qm - np.einsum("hij,hj->hi", R, pm)
    return R, t


def ransac_register(
    src: np.ndarray, ref: np.ndarray, config: RegistrationConfig = RegistrationConfig(),
    weights: np.ndarray | None = None, tolerances: np.ndarray | None = None,
) -> Registration | None:
    """Robust transform from matched centroids ``src`` (M, 3) -> ``ref`` (M, 3), or None when no
    hypothesis gathers ``config.min_inliers`` inliers (or M is below the minimal set).

    ``weights`` (M,) (e.g. similarities, > 0) weigh the refit. ``tolerances`` (M,) metres widen
    each match's inlier threshold and Cauchy scale: a centroid known to be uncertain (an object
    cropped differently on the two sides, see :func:`crop_tolerances`) stays an inlier but weighs
    little, so whole objects whose centroids agree exactly decide the transform."""
    p = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(ref, dtype=np.float64).reshape(-1, 3)
    if p.shape != q.shape:
        raise ValueError(f"src and ref must have the same shape, got {p.shape} and {q.shape}")
    k, thr, m = _MIN_SET[config.mode], float(config.inlier_threshold), len(p)
    if m < max(k, config.min_inliers):
        return None
    tol = np.zeros(m) if tolerances is None else np.asarray(tolerances, dtype=np.float64).reshape(m)
    limit = thr + tol  # (M,) per-match inlier distance
    rng = np.random.default_rng(config.seed)
    sets = _minimal_sets(m, k, config.max_iterations, rng)
    R, t = _yaw_hypotheses(p, q, sets, thr) if config.mode == "yaw" else _se3_hypotheses(p, q, sets)
    if not len(R):
        return None
    res2 = np.sum((np.einsum("hij,mj->hmi", R, p) + t[:, None, :] - q[None]) ** 2, axis=2)  # (H, M)
    cost = np.minimum(res2 / limit**2, 1.0).sum(axis=1)  # MSAC, each match's cost in [0, 1]
    best = int(np.argmin(cost))  # ties: the first hypothesis
    inl = np.nonzero(res2[best] < limit**2)[0]
    if len(inl) < k:
        return None
    w = np.ones(m) if weights is None else np.asarray(weights, dtype=np.float64).reshape(m)
    w = w / (1.0 + (tol / thr) ** 2)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R[best], t[best]
    for _ in range(5):  # refit until the inlier set is stable
        T = fit_rigid(p[inl], q[inl], w[inl], config.mode)
        new = np.nonzero(_residuals(T, p, q) < limit)[0]
        if len(new) < k or np.array_equal(new, inl):
            break
        inl = new
    T = _irls(T, p[inl], q[inl], w[inl], config.irls_scale * thr + tol[inl], config)
    return _result(T, p, q, limit, config)


def _irls(T: np.ndarray, p: np.ndarray, q: np.ndarray, w: np.ndarray, scale: np.ndarray,
          config: RegistrationConfig) -> np.ndarray:
    """Iteratively reweighted refit on the inliers with Cauchy weights w / (1 + (r / scale)^2),
    so matches whose centroids agree exactly dominate those shifted by cropping."""
    for _ in range(config.irls_iterations):
        r = _residuals(T, p, q)
        new = fit_rigid(p, q, w / (1.0 + (r / scale) ** 2), config.mode)
        step = np.abs(new - T).max()
        T = new
        if step < 1e-7:
            break
    return T


def _result(T: np.ndarray, p: np.ndarray, q: np.ndarray, limit: np.ndarray,
            config: RegistrationConfig) -> Registration | None:
    k = _MIN_SET[config.mode]
    residuals = _residuals(T, p, q)
    inl = np.nonzero(residuals < limit)[0].astype(np.int64)
    if len(inl) < config.min_inliers:
        return None
    rmse = float(np.sqrt(np.mean(residuals[inl] ** 2)))
    confidence = (len(inl) / len(p)) * (1.0 - 2.0 ** -(len(inl) - k))
    T = T.copy()
    for arr in (T, inl, residuals):
        arr.setflags(write=False)
    return Registration(T=T, inliers=inl, rmse=rmse, residuals=residuals, confidence=float(confidence))


def crop_tolerances(src_sizes: np.ndarray, ref_sizes: np.ndarray, share: float = 0.5) -> np.ndarray:
    """float64 (M,) centroid uncertainty (metres) of matched boxes that may be cropped.

    When two sub-scans cut an object at different places, its visible box centres differ by up to
    half the object's extent along the cut, and that extent is at most the sum of the two visible
    extents. ``share`` * that bound, with the largest horizontal extent of each side, is the
    tolerance: big objects (walls, floors, beds; the ones cuts cross) stay inliers but weigh
    little, small ones decide. ``src_sizes``/``ref_sizes`` are (M, 3) box sizes; NaN rows give 0.
    """
    s = np.asarray(src_sizes, dtype=np.float64).reshape(-1, 3)
    r = np.asarray(ref_sizes, dtype=np.float64).reshape(-1, 3)
    bound = 0.5 * (s[:, :2].max(axis=1) + r[:, :2].max(axis=1))
    return np.nan_to_num(share * bound, nan=0.0)


# -- ICP --------------------------------------------------------------------------------------
def icp_refine(
    T: np.ndarray, src_points: np.ndarray, ref_points: np.ndarray, config: RegistrationConfig = RegistrationConfig(),
    distances: Sequence[float] | None = None,
) -> np.ndarray:
    """Point-to-point ICP from the initial ``T`` (4, 4): ``src_points`` (N, 3) and ``ref_points``
    (K, 3) are the matched objects' points in their own frames. Returns the refined (4, 4); the
    initial ``T`` when too few points pair up within ``config.icp_max_distance``.

    ``distances``: a coarse-to-fine schedule of correspondence distances (metres), each run for up
    to ``config.icp_iterations`` iterations from where the previous one ended, on one k-d tree and
    one subsample (default: ``config.icp_max_distance`` alone)."""
    p = np.asarray(src_points, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(ref_points, dtype=np.float64).reshape(-1, 3)
    if len(p) < 10 or len(q) < 10:
        return np.asarray(T, dtype=np.float64)
    if len(p) > config.icp_max_points:
        idx = np.random.default_rng(config.seed).choice(len(p), config.icp_max_points, replace=False)
        p = p[np.sort(idx)]
    tree = cKDTree(q, balanced_tree=False)  # sliding-midpoint splits: a faster build, the same nearest neighbours
    current = np.asarray(T, dtype=np.float64).copy()
    for max_distance in (config.icp_max_distance,) if distances is None else distances:
        for _ in range(config.icp_iterations):
            moved = p @ current[:3, :3].T + current[:3, 3]
            dist, j = tree.query(moved, distance_upper_bound=max_distance)
            ok = np.isfinite(dist)
            if ok.sum() < 10:
                break
            new = fit_rigid(p[ok], q[j[ok]], mode=config.mode)
            step = np.abs(new - current).max()
            current = new
            if step < 1e-5:
                break
    return current


# -- the whole pipeline -----------------------------------------------------------------------
def register_matches(
    src_centroids: np.ndarray,
    ref_centroids: np.ndarray,
    matches: np.ndarray | Sequence[Sequence[int]],
    *,
    weights: np.ndarray | None = None,
    tolerances: np.ndarray | None = None,
    src_points: Sequence[np.ndarray | None] | None = None,
    ref_points: Sequence[np.ndarray | None] | None = None,
    config: RegistrationConfig = RegistrationConfig(),
) -> Registration | None:
    """Register two fragments from candidate node matches.

    Args:
        src_centroids: float (Ns, 3) one position per source node.
        ref_centroids: float (Nr, 3) one position per reference node.
        matches: int (M, 2) candidate pairs ``[source index, reference index]`` (one source node
            may appear in several candidates).
        weights: optional float (M,) > 0 weighing the refit (e.g. the similarities).
        tolerances: optional float (M,) extra inlier distance per match (metres), e.g.
            :func:`crop_tolerances`.
        src_points / ref_points: optional per-node point clouds (float (n, 3) or None); ICP runs on
            the inlier pairs whose two nodes both have points.
        config: thresholds, mode, seed.

    Returns:
        A :class:`Registration` whose ``inliers`` index ``matches``, or None when the matches
        cannot be put into one frame (fewer than ``config.min_inliers`` consistent ones).
    """
    mt = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
    sc = np.asarray(src_centroids, dtype=np.float64).reshape(-1, 3)
    rc = np.asarray(ref_centroids, dtype=np.float64).reshape(-1, 3)
    if not len(mt):
        return None
    p, q = sc[mt[:, 0]], rc[mt[:, 1]]
    reg = ransac_register(p, q, config, weights, tolerances)
    if reg is None or not config.icp or src_points is None or ref_points is None:
        return reg
    pairs = [(src_points[mt[i, 0]], ref_points[mt[i, 1]]) for i in reg.inliers]
    pairs = [(a, b) for a, b in pairs if a is not None and b is not None and len(a) and len(b)]
    if not pairs:
        return reg
    T = icp_refine(reg.T, np.concatenate([a for a, _ in pairs]), np.concatenate([b for _, b in pairs]), config)
    tol = np.zeros(len(p)) if tolerances is None else np.asarray(tolerances, dtype=np.float64).reshape(-1)
    refined = _result(T, p, q, config.inlier_threshold + tol, config)
    return refined if refined is not None else reg
