"""P and M: object point sampling, canonicalisation and a small PointNet.

PointNet (Qi et al., CVPR 2017): a shared per-point MLP, then a symmetric max-pool over points.
Every object is centred on its own points and scaled to the unit sphere, so the embedding depends
on shape, not on where the object stands; the log radius is kept as a global feature (size
matters for telling objects apart). With ``yaw_canonical`` each object is turned to its PCA yaw
(principal horizontal axis along +x, sign fixed by the third moment), so a rotation of the
fragment about gravity leaves the input unchanged. Sampling is deterministic (it depends on the
point count and the geometry only) so a rigidly moved copy yields the same samples.

With ``ModelConfig.point_context`` the P and M heads also read where the object stands under
gravity (:func:`context_features`: bottom and top above the fragment's floor, log extents), which
the unit-sphere shape drops and which a scan and a CAD mesh of one object share.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict

import numpy as np
import torch
from torch import nn

#: Channels of one point fed to the PointNet: canonical xyz, rgb in [0, 1], a colour flag.
POINT_CHANNELS = 7
#: Points per group in the PointNet's inference path (16k points x 64 channels = 4 MB of float32).
INFERENCE_CHUNK_POINTS = 16384


def _presample(n: int, presample: int) -> np.ndarray:
    if n > presample:
        return np.sort(np.random.default_rng(n).choice(n, presample, replace=False))
    return np.arange(n)


try:  # a compiled farthest point sampler (C++); the numpy loop below is the fallback
    import fpsample as _fpsample
except ImportError:  # pragma: no cover - installed with the server on the supported platforms
    _fpsample = None


def farthest_point_sample_batch(clouds: list[np.ndarray], k: int, presample: int = 8192, *,
                                compiled: bool = True) -> list[np.ndarray]:
    """Farthest point sampling of several clouds at once: indices (k,) int64 into each float (N_b, 3).

    Deterministic: clouds above ``presample`` are first subsampled with a generator seeded by N;
    the first point is the one farthest from the centroid. With N <= k every point is kept and
    indices repeat (a PointNet max-pool ignores duplicates).

    With ``compiled`` and the ``fpsample`` package installed, each cloud is sampled by fpsample
    (the same algorithm, the same start point; float32 distances; its bucket sampler where it
    can start there, else ``fps_sampling``: :func:`_fps_compiled`): the same indices as the numpy
    loop on real scans (all 67 objects of scene0000, test), 7x faster there and 3-4x more with
    the bucket sampler. Only exact distance ties (grids, duplicated points) may be broken
    differently; the result is farthest point sampling either way (test).
    """
    out: list[np.ndarray | None] = [None] * len(clouds)
    todo = []
    for b, pts in enumerate(clouds):
        n = pts.shape[0]
        if n == 0:
            raise ValueError("farthest_point_sample: empty point cloud")
        base = _presample(n, presample)
        if base.shape[0] <= k:
            out[b] = base[np.resize(np.arange(base.shape[0]), k)]
        else:
            todo.append((b, base))
    if todo and compiled and _fpsample is not None:
        for b, base in todo:
            out[b] = base[_fps_compiled(clouds[b][base], k)]
    elif todo:
        m = max(base.shape[0] for _, base in todo)
        P = np.zeros((3, len(todo), m))  # (3, B, M) padded; per-axis planes keep every op contiguous
        valid = np.zeros((len(todo), m), dtype=bool)
        for r, (b, base) in enumerate(todo):
            pts = clouds[b][base].astype(np.float64)
            P[:, r, :len(base)] = (pts - pts.mean(axis=0)).T  # centred: rounding independent of the frame
            valid[r, :len(base)] = True
        X, Y, Z = P
        dist = np.where(valid, X * X + Y * Y + Z * Z, -1.0)  # (B, M); padding never wins the argmax
        cur = dist.argmax(axis=1)  # (B,) the point farthest from the centroid
        dist = np.where(valid, np.inf, -1.0)
        rows = np.arange(len(todo))
        chosen = np.empty((len(todo), k), dtype=np.int64)
        for i in range(k):
            chosen[:, i] = cur
            dx = X - X[rows, cur][:, None]
            dy = Y - Y[rows, cur][:, None]
            dz = Z - Z[rows, cur][:, None]
            np.minimum(dist, dx * dx + dy * dy + dz * dz, out=dist)
            cur = dist.argmax(axis=1)
        for r, (b, base) in enumerate(todo):
            out[b] = base[chosen[r]]
    return out  # type: ignore[return-value]


#: Height of the k-d tree of fpsample's bucket sampler (buckets of 2**3 points: the fastest on
#: objects of 512-2,000 points, docs/BENCHMARKS.md, Upload, session 16).
BUCKET_HEIGHT = 3


def _fps_compiled(points: np.ndarray, k: int) -> np.ndarray:
    """Indices (k,) int64 into ``points`` (N > k, 3) by fpsample, from the point farthest from the centroid.

    First by its bucket sampler (QuickFPS: exact farthest point sampling, 3x faster here), which
    starts from the point its k-d tree build leaves at ``start_idx`` (fpsample 1.0.2 indexes the
    points after the build reorders them), not from the input's ``start_idx``. So the start point
    goes first and the cloud is mirrored, axis by axis, to put it on the low side of the centroid:
    a point at index 0 on the low side of every split stays at index 0. Whether it did is read off
    the first index returned; where it did not (2 % of objects), the plain sampler runs."""
    pts = points.astype(np.float64)
    pts -= pts.mean(axis=0)  # centred: rounding independent of the frame
    start = int(np.argmax(np.einsum("ij,ij->i", pts, pts)))
    got = _fps_bucket(pts, start, k)
    if got is not None:
        return got
    return np.asarray(_fpsample.fps_sampling(np.ascontiguousarray(pts, dtype=np.float32), k, start_idx=start),
                      dtype=np.int64)


def _fps_bucket(pts: np.ndarray, start: int, k: int) -> np.ndarray | None:
    """fpsample's bucket sampler from ``start`` on the centred float64 (N, 3) ``pts``, or None
    when its k-d tree build moved the start point away from index 0 (see :func:`_fps_compiled`)."""
    if len(pts) < 2 ** BUCKET_HEIGHT:
        return None
    order = np.r_[start, np.arange(start), np.arange(start + 1, len(pts))]
    mirrored = pts[order] * np.where(pts[start] > 0, -1.0, 1.0)  # exact: sign flips
    got = np.asarray(_fpsample.bucket_fps_kdline_sampling(np.ascontiguousarray(mirrored, dtype=np.float32), k,
                                                          h=BUCKET_HEIGHT, start_idx=0), dtype=np.int64)
    return order[got] if got[0] == 0 else None


def farthest_point_sample(points: np.ndarray, k: int, presample: int = 8192) -> np.ndarray:
    """Indices (k,) int64 into ``points`` float (N, 3): see :func:`farthest_point_sample_batch`."""
    return farthest_point_sample_batch([points], k, presample)[0]


def sample_mesh_surface(vertices: np.ndarray, faces: np.ndarray, k: int) -> np.ndarray:
    """k points float32 (k, 3) drawn uniformly by area on a triangle mesh (seeded by the face
    count, deterministic); see :func:`sample_mesh_surfaces`."""
    return sample_mesh_surfaces([(vertices, faces)], k)[0]


#: Per face count, the draws of a mesh's generator (see :func:`_mesh_draws`); bounded LRU.
_DRAWS: "OrderedDict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]" = OrderedDict()
_DRAWS_SIZE = 64  # entries of 4 x k float64 (64 kB each at k = 2,048)
_DRAWS_LOCK = threading.Lock()
_SAMPLE_CHUNK = 8192  # points per piece of the per-point sampling arithmetic (200 kB of float64 each)


def _mesh_draws(n_faces: int, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The draws of a mesh with ``n_faces`` faces: the face-choice uniforms sorted, their order,
    and the barycentric (u, w) already folded into the triangle. They depend on (n_faces, k) only
    (the generator is seeded by the face count), so meshes with equal face counts share them."""
    key = (int(n_faces), int(k))
    with _DRAWS_LOCK:
        d = _DRAWS.get(key)
        if d is not None:
            _DRAWS.move_to_end(key)
            return d
    rng = np.random.default_rng(key[0])
    x, u, w = rng.random(k), rng.random(k), rng.random(k)  # the order Generator.choice + two random() consume
    flip = u + w > 1
    u, w = np.where(flip, 1 - u, u), np.where(flip, 1 - w, w)
    order = np.argsort(x, kind="stable")
    d = (x[order], order, u, w)
    for a in d:
        a.setflags(write=False)
    with _DRAWS_LOCK:
        _DRAWS[key] = d
        while len(_DRAWS) > _DRAWS_SIZE:
            _DRAWS.popitem(last=False)
    return d


def sample_mesh_surfaces(meshes: list[tuple[np.ndarray, np.ndarray]], k: int) -> np.ndarray:
    """:func:`sample_mesh_surface` of several (vertices, faces) meshes at once: float32 (B, k, 3).

    The same draws and the same float64 arithmetic as the original one-mesh sampler
    (``Generator.choice(F, k, p=area / total)``, then ``u, w = random(k), random(k)`` folded into
    the triangle, point = a + u (b - a) + w (c - a)), so the samples are identical bit for bit; the
    per-point work is done for all meshes together. The face of each draw x is the number of
    entries of the area CDF <= x (what ``choice`` computes with ``searchsorted(side="right")``);
    it is counted from the other side, one search of each CDF entry among the sorted draws, which
    is exact and costs O(F log k + k) instead of O(k log F) with unpredictable branches."""
    out = np.empty((len(meshes), k, 3), dtype=np.float32)
    with_faces = [b for b, (_, faces) in enumerate(meshes) if faces.shape[0] > 0]
    for b in sorted(set(range(len(meshes))) - set(with_faces)):
        v = meshes[b][0].astype(np.float64)
        out[b] = v[np.resize(np.arange(v.shape[0]), k)]
    if not with_faces:
        return out
    v_off = np.cumsum([0] + [meshes[b][0].shape[0] for b in with_faces])
    f_off = np.cumsum([0] + [meshes[b][1].shape[0] for b in with_faces])
    verts = np.concatenate([meshes[b][0] for b in with_faces]).astype(np.float64)
    faces = np.concatenate([meshes[b][1].astype(np.int64) + v_off[r] for r, b in enumerate(with_faces)])
    tri = verts[faces]  # (F, 3, 3)
    tri[:, 1] -= tri[:, 0]  # edge vectors b - a, c - a
    tri[:, 2] -= tri[:, 0]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1], tri[:, 2]), axis=1)
    counts, orders, us, ws, rows = [], [], [], [], []
    for r, b in enumerate(with_faces):
        a = area[f_off[r]:f_off[r + 1]]
        total = a.sum()
        if not np.isfinite(total) or total <= 0:
            v = meshes[b][0].astype(np.float64)
            out[b] = v[np.resize(np.arange(v.shape[0]), k)]
            continue
        xs, order, u, w = _mesh_draws(f_off[r + 1] - f_off[r], k)
        cdf = (a / total).cumsum()  # what Generator.choice(p=...) does, so the draws are identical
        cdf /= cdf[-1]
        # c[j] = #{i: xs[i] < cdf[j]}; the sorted draw i lies at or past cdf[j] iff i >= c[j]
        c = xs.searchsorted(cdf, side="left") + len(rows) * (k + 1)
        counts.append(c), orders.append(order), us.append(u), ws.append(w), rows.append(b)
    if rows:
        n = len(rows)
        per_sorted = np.bincount(np.concatenate(counts), minlength=n * (k + 1)).reshape(n, k + 1)
        per_sorted = per_sorted.cumsum(axis=1)[:, :k]  # (n, k) face of the i-th smallest draw
        f = np.empty((n, k), dtype=np.int64)
        np.put_along_axis(f, np.stack(orders), per_sorted, axis=1)
        f += f_off[[with_faces.index(b) for b in rows]][:, None]  # rows of the concatenated faces
        corner, e1, e2 = (np.ascontiguousarray(tri[:, i]) for i in range(3))  # (F, 3) each
        f, u, w = f.ravel(), np.stack(us).reshape(-1, 1), np.stack(ws).reshape(-1, 1)
        pts_out = np.empty((n * k, 3), dtype=np.float32)
        for s in range(0, n * k, _SAMPLE_CHUNK):  # cache-sized pieces: a + u (b - a) + w (c - a)
            fs = f[s:s + _SAMPLE_CHUNK]
            pts = np.take(e1, fs, axis=0)
            pts *= u[s:s + _SAMPLE_CHUNK]
            pts += np.take(corner, fs, axis=0)
            g = np.take(e2, fs, axis=0)
            g *= w[s:s + _SAMPLE_CHUNK]
            pts += g
            pts_out[s:s + _SAMPLE_CHUNK] = pts
        out[rows] = pts_out.reshape(n, k, 3)
    return out


#: Context features of one P or M object (``ModelConfig.point_context``): its bottom and top above
#: the fragment's floor (metres) and the logs of its two horizontal principal extents and of its
#: vertical extent. All are invariant to a rotation of the fragment about +z and any translation.
CONTEXT_DIM = 5
_MIN_EXTENT = 0.01  # metres: the log of a flat object's extent stays finite


def fragment_floor(nodes) -> float | None:  # noqa: ANN001 - Sequence[Node]
    """The lowest z of the fragment's geometry (box bottoms, points, mesh vertices), or None."""
    lows = []
    for n in nodes:
        if n.box is not None:
            lows.append(float(n.box.center[2] - n.box.size[2] / 2))
        if n.points is not None and len(n.points):
            lows.append(float(n.points[:, 2].min()))
        if n.mesh is not None and len(n.mesh.vertices):
            lows.append(float(n.mesh.vertices[:, 2].min()))
    return min(lows) if lows else None


def context_features(clouds: list[np.ndarray], floor: float) -> np.ndarray:
    """float32 (B, CONTEXT_DIM) for B objects given as float (K_b, 3) points (see CONTEXT_DIM): the
    horizontal extents are the spans along the principal axes of the xy covariance (its angle in
    closed form), largest first. All objects at once: one concatenation, segment reductions."""
    out = np.zeros((len(clouds), CONTEXT_DIM), dtype=np.float32)
    if not len(clouds):
        return out
    counts = np.fromiter((len(c) for c in clouds), dtype=np.int64, count=len(clouds))
    if (counts == 0).any():
        raise ValueError("context_features: an object without points")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    p = np.concatenate(clouds).astype(np.float64)
    z = p[:, 2]
    xy = p[:, :2] - np.repeat(np.add.reduceat(p[:, :2], starts, axis=0) / counts[:, None], counts, axis=0)
    x, y = xy[:, 0], xy[:, 1]
    theta = 0.5 * np.arctan2(2.0 * np.add.reduceat(x * y, starts), np.add.reduceat(x * x - y * y, starts))
    c, s = np.repeat(np.cos(theta), counts), np.repeat(np.sin(theta), counts)
    u, v = x * c + y * s, y * c - x * s
    span_u = np.maximum.reduceat(u, starts) - np.minimum.reduceat(u, starts)
    span_v = np.maximum.reduceat(v, starts) - np.minimum.reduceat(v, starts)
    lo, hi = np.minimum.reduceat(z, starts), np.maximum.reduceat(z, starts)
    out[:, 0], out[:, 1] = lo - floor, hi - floor
    spans = np.stack([np.maximum(span_u, span_v), np.minimum(span_u, span_v), hi - lo], axis=1)
    out[:, 2:] = np.log(np.maximum(spans, _MIN_EXTENT))
    return out


def canonicalize(points: np.ndarray, yaw_canonical: bool = True) -> tuple[np.ndarray, float]:
    """Centre, PCA-yaw align (principal horizontal axis on +x, sign by the third moment) and
    unit-sphere scale one object; returns (float32 (K, 3), log radius). See :func:`canonicalize_batch`."""
    xyz, log_r = canonicalize_batch(np.asarray(points)[None], yaw_canonical)
    return xyz[0], float(log_r[0])


def canonicalize_batch(points: np.ndarray, yaw_canonical: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """:func:`canonicalize` of B objects of K points each, float (B, K, 3) -> (float32 (B, K, 3), (B,) log radius)."""
    p = points.astype(np.float64)
    if p.shape[1]:
        # the mean over points, summed in the same order as p.mean(axis=1) (a test checks it is
        # bit-identical) but without numpy's slow strided reduction
        p -= (np.einsum("bki->bi", p) / p.shape[1])[:, None, :]
    if yaw_canonical and p.shape[1] >= 2:
        x, y = p[..., 0], p[..., 1]
        axis = canonical_axes(p)
        c, s = axis[:, 0:1], axis[:, 1:2]
        rx, ry = c * x + s * y, -s * x + c * y
        p[..., 0], p[..., 1] = rx, ry
    r = np.sqrt(np.einsum("bki,bki->bk", p, p).max(axis=1)) if p.shape[1] else np.zeros(p.shape[0])
    scale = np.where(r > 1e-9, r, 1.0)
    p /= scale[:, None, None]
    return p.astype(np.float32), np.log(np.maximum(r, 1e-4))


def canonical_axes(centred: np.ndarray) -> np.ndarray:
    """float64 (B, 2): the unit horizontal direction each of B centred objects (float64 (B, K, 3),
    K >= 2) is turned onto +x by :func:`canonicalize_batch`: the principal axis of its xy
    covariance, pointing where the third moment along it is positive."""
    xy = centred[..., :2]
    cov = np.matmul(xy.transpose(0, 2, 1), xy) / centred.shape[1]
    _, evecs = np.linalg.eigh(cov)
    axis = evecs[:, :, 1]  # (B, 2) principal horizontal direction
    proj = np.matmul(xy, axis[:, :, None])[..., 0]
    return np.where(((proj * proj * proj).sum(axis=1) < 0)[:, None], -axis, axis)


def point_features_batch(points: np.ndarray, colors: np.ndarray | None, yaw_canonical: bool = True
                         ) -> tuple[np.ndarray, np.ndarray]:
    """PointNet inputs of B sampled objects: points (B, K, 3), colours uint8 (B, K, 3) or None ->
    (float32 (B, K, 7), (B,) log radius); see :func:`point_features`."""
    xyz, log_r = canonicalize_batch(points, yaw_canonical)
    feat = np.zeros(xyz.shape[:2] + (POINT_CHANNELS,), dtype=np.float32)
    feat[..., :3] = xyz
    if colors is not None:
        feat[..., 3:6] = colors.astype(np.float32) / 255.0
        feat[..., 6] = 1.0
    return feat, log_r


def point_features(points: np.ndarray, colors: np.ndarray | None, k: int, presample: int = 8192,
                   yaw_canonical: bool = True, idx: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """One object's PointNet input: float32 (k, 7) [xyz, rgb, has_rgb] and its log radius.

    ``idx`` (k,) are precomputed sample indices (e.g. from :func:`farthest_point_sample_batch`)."""
    if idx is None:
        idx = farthest_point_sample(points, k, presample)
    feat, log_r = point_features_batch(points[idx][None], None if colors is None else colors[idx][None], yaw_canonical)
    return feat[0], float(log_r[0])


class PointNet(nn.Module):
    """Shared per-point MLP + max-pool, then the object's log radius appended.

    Args:
        widths: per-point layer widths, e.g. (64, 128, 256); the output has ``widths[-1] + 1``.
        in_channels: channels per point (default 7: xyz, rgb, colour flag).
        yaw_turns: 1, 2 or 4. With 2 (4) the pooled features are the mean of those of the
            canonical points and of the same points turned by 180 degrees (and by +-90 degrees)
            about +z: the embedding no longer depends on the direction the canonical frame picked
            along its principal axis (and on which horizontal axis it took as principal), which
            PCA cannot fix for (nearly) symmetric objects or a crop that changes the footprint.
            1 (the default and every earlier checkpoint's) is the canonical points alone.

    Shapes:
        points (B, K, C), log_radius (B,) -> (B, widths[-1] + 1).
    """

    def __init__(self, widths: tuple[int, ...] = (64, 128, 256), in_channels: int = POINT_CHANNELS,
                 yaw_turns: int = 1):
        super().__init__()
        if yaw_turns not in (1, 2, 4):
            raise ValueError(f"yaw_turns must be 1, 2 or 4, not {yaw_turns}")
        layers: list[nn.Module] = []
        c = in_channels
        for i, w in enumerate(widths):
            layers.append(nn.Linear(c, w))
            if i < len(widths) - 1:
                # LayerNorm per point: unlike BatchNorm it behaves the same in train and eval and
                # with one small fragment per step (SGAligner computed BatchNorm and dropped it).
                layers += [nn.LayerNorm(w), nn.ReLU()]
            c = w
        self.mlp = nn.Sequential(*layers)
        self.out_dim = widths[-1] + 1
        self.yaw_turns = yaw_turns

    def forward(self, points: torch.Tensor, log_radius: torch.Tensor) -> torch.Tensor:
        if points.shape[0] == 0:
            return points.new_zeros((0, self.out_dim))
        b = points.shape[0]
        if self.yaw_turns > 1:
            points = turned_copies(points, self.yaw_turns)  # (T * B, K, C)
        if torch.is_grad_enabled():
            pooled = self.mlp(points).amax(dim=1)  # (B, K, W) -> (B, W)
        else:
            pooled = self._pooled_inference(points)
        if self.yaw_turns > 1:
            pooled = pooled.view(self.yaw_turns, b, -1).mean(dim=0)
        return torch.cat([pooled, log_radius[:, None]], dim=1)  # (B, W + 1)

    def _pooled_inference(self, points: torch.Tensor, chunk_points: int | None = None) -> torch.Tensor:
        """The same max-pooled features with less memory traffic (inference only): ReLU in place,
        and the last layer's bias added after the max (max_k(x_k + b) = max_k(x_k) + b exactly,
        rounding included, since adding b is monotonic), so the largest activation tensor is
        written once by a plain matrix product. Objects go through in groups of about
        ``chunk_points`` points (default :data:`INFERENCE_CHUNK_POINTS`): every per-point tensor
        of a group stays in the CPU cache and the allocator reuses its blocks instead of mapping
        fresh pages for a (B*K, W) tensor on every call (3x faster for 30 meshes of 2,048 points).
        Each object's rows are computed by the same operations whatever the group, so the result
        does not depend on the grouping (a test checks it against the training path)."""
        layers = list(self.mlp)
        last: nn.Linear = layers[-1]  # type: ignore[assignment]
        b, k = points.shape[0], points.shape[1]
        step = max(1, (chunk_points or INFERENCE_CHUNK_POINTS) // max(k, 1))
        wt = last.weight.t()
        out = points.new_empty((b, last.out_features))
        for s in range(0, b, step):
            h = points[s:s + step]
            for layer in layers[:-1]:
                h = torch.relu_(h) if isinstance(layer, nn.ReLU) else layer(h)
            torch.amax(torch.matmul(h, wt), dim=1, out=out[s:s + step])
        return out + last.bias


def turned_copies(points: torch.Tensor, turns: int) -> torch.Tensor:
    """(turns * B, K, C): ``points`` (B, K, C), then the same turned about +z by 180 degrees and,
    with ``turns`` = 4, by +90 and -90 degrees (channels 0 and 1 are x and y; the rest is kept)."""
    x, y = points[..., 0:1], points[..., 1:2]
    rest = points[..., 2:]
    copies = [points, torch.cat([-x, -y, rest], dim=-1)]
    if turns == 4:
        copies += [torch.cat([-y, x, rest], dim=-1), torch.cat([y, -x, rest], dim=-1)]
    return torch.cat(copies, dim=0)
