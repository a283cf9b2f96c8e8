"""P and M: object point sampling, canonicalisation and a small PointNet.

PointNet (Qi et al., CVPR 2017): a shared per-point MLP, then a symmetric max-pool over points.
Every object is centred on its own points and scaled to the unit sphere, so the embedding depends
on shape, not on where the object stands; the log radius is kept as a global feature (size
matters for telling objects apart). With ``yaw_canonical`` each object is turned to its PCA yaw
(principal horizontal axis along +x, sign fixed by the third moment), so a rotation of the
fragment about gravity leaves the input unchanged. Sampling is deterministic (it depends on the
point count and the geometry only) so a rigidly moved copy yields the same samples.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

#: Channels of one point fed to the PointNet: canonical xyz, rgb in [0, 1], a colour flag.
POINT_CHANNELS = 7


def _presample(n: int, presample: int) -> np.ndarray:
    if n > presample:
        return np.sort(np.random.default_rng(n).choice(n, presample, replace=False))
    return np.arange(n)


def farthest_point_sample_batch(clouds: list[np.ndarray], k: int, presample: int = 8192) -> list[np.ndarray]:
    """Farthest point sampling of several clouds at once: indices (k,) int64 into each float (N_b, 3).

    Deterministic: clouds above ``presample`` are first subsampled with a generator seeded by N;
    the first point is the one farthest from the centroid. With N <= k every point is kept and
    indices repeat (a PointNet max-pool ignores duplicates).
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
    if todo:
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


def farthest_point_sample(points: np.ndarray, k: int, presample: int = 8192) -> np.ndarray:
    """Indices (k,) int64 into ``points`` float (N, 3): see :func:`farthest_point_sample_batch`."""
    return farthest_point_sample_batch([points], k, presample)[0]


def sample_mesh_surface(vertices: np.ndarray, faces: np.ndarray, k: int) -> np.ndarray:
    """k points float32 (k, 3) drawn uniformly by area on a triangle mesh (seeded by the face
    count, deterministic); see :func:`sample_mesh_surfaces`."""
    return sample_mesh_surfaces([(vertices, faces)], k)[0]


def sample_mesh_surfaces(meshes: list[tuple[np.ndarray, np.ndarray]], k: int) -> np.ndarray:
    """:func:`sample_mesh_surface` of several (vertices, faces) meshes at once: float32 (B, k, 3).

    The same draws and the same float64 arithmetic as the one-mesh function (each mesh's generator
    is seeded by its face count and consumed in the same order), so the samples are identical; the
    per-face and per-point work is done for all meshes together."""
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
    corner = verts[faces[:, 0]]
    e1, e2 = verts[faces[:, 1]] - corner, verts[faces[:, 2]] - corner
    area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
    picks, us, ws, rows = [], [], [], []
    for r, b in enumerate(with_faces):
        a = area[f_off[r]:f_off[r + 1]]
        total = a.sum()
        if not np.isfinite(total) or total <= 0:
            v = meshes[b][0].astype(np.float64)
            out[b] = v[np.resize(np.arange(v.shape[0]), k)]
            continue
        rng = np.random.default_rng(int(f_off[r + 1] - f_off[r]))
        cdf = (a / total).cumsum()  # what Generator.choice(p=...) does, so the draws are identical
        cdf /= cdf[-1]
        picks.append(cdf.searchsorted(rng.random(k), side="right") + f_off[r])
        us.append(rng.random(k)), ws.append(rng.random(k)), rows.append(b)
    if rows:
        f = np.stack(picks)  # (B', k) rows of the concatenated faces
        u, w = np.stack(us), np.stack(ws)
        flip = u + w > 1
        u, w = np.where(flip, 1 - u, u), np.where(flip, 1 - w, w)
        pts = corner[f]
        pts += u[..., None] * e1[f]
        pts += w[..., None] * e2[f]
        out[rows] = pts
    return out


def canonicalize(points: np.ndarray, yaw_canonical: bool = True) -> tuple[np.ndarray, float]:
    """Centre, PCA-yaw align (principal horizontal axis on +x, sign by the third moment) and
    unit-sphere scale one object; returns (float32 (K, 3), log radius). See :func:`canonicalize_batch`."""
    xyz, log_r = canonicalize_batch(np.asarray(points)[None], yaw_canonical)
    return xyz[0], float(log_r[0])


def canonicalize_batch(points: np.ndarray, yaw_canonical: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """:func:`canonicalize` of B objects of K points each, float (B, K, 3) -> (float32 (B, K, 3), (B,) log radius)."""
    p = points.astype(np.float64)
    p -= p.mean(axis=1, keepdims=True)
    if yaw_canonical and p.shape[1] >= 2:
        x, y = p[..., 0], p[..., 1]
        xy = p[..., :2]
        cov = np.matmul(xy.transpose(0, 2, 1), xy) / p.shape[1]
        _, evecs = np.linalg.eigh(cov)
        axis = evecs[:, :, 1]  # (B, 2) principal horizontal direction
        proj = np.matmul(xy, axis[:, :, None])[..., 0]
        axis = np.where(((proj * proj * proj).sum(axis=1) < 0)[:, None], -axis, axis)
        c, s = axis[:, 0:1], axis[:, 1:2]
        rx, ry = c * x + s * y, -s * x + c * y
        p[..., 0], p[..., 1] = rx, ry
    r = np.sqrt(np.einsum("bki,bki->bk", p, p).max(axis=1)) if p.shape[1] else np.zeros(p.shape[0])
    scale = np.where(r > 1e-9, r, 1.0)
    p /= scale[:, None, None]
    return p.astype(np.float32), np.log(np.maximum(r, 1e-4))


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

    Shapes:
        points (B, K, C), log_radius (B,) -> (B, widths[-1] + 1).
    """

    def __init__(self, widths: tuple[int, ...] = (64, 128, 256), in_channels: int = POINT_CHANNELS):
        super().__init__()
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

    def forward(self, points: torch.Tensor, log_radius: torch.Tensor) -> torch.Tensor:
        if points.shape[0] == 0:
            return points.new_zeros((0, self.out_dim))
        if torch.is_grad_enabled():
            pooled = self.mlp(points).amax(dim=1)  # (B, K, W) -> (B, W)
        else:
            pooled = self._pooled_inference(points)
        return torch.cat([pooled, log_radius[:, None]], dim=1)  # (B, W + 1)

    def _pooled_inference(self, points: torch.Tensor) -> torch.Tensor:
        """The same max-pooled features with less memory traffic (inference only): ReLU in place,
        and the last layer's bias added after the max (max_k(x_k + b) = max_k(x_k) + b exactly,
        rounding included, since adding b is monotonic), so the largest activation tensor is
        written once by a plain matrix product."""
        layers = list(self.mlp)
        h = points
        for layer in layers[:-1]:
            h = torch.relu_(h) if isinstance(layer, nn.ReLU) else layer(h)
        last: nn.Linear = layers[-1]  # type: ignore[assignment]
        return torch.matmul(h, last.weight.t()).amax(dim=1) + last.bias
