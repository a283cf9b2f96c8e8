"""Simulated scanning of meshes: partial, noisy, coloured point clouds of what a robot sees.

For each object, points are sampled area-uniformly on its *visible* triangles: faces looking down
(bottoms on the floor) and faces looking into the wall the object backs onto are never seen.
Then occlusion removes parts (a spherical hole where something stood in front, or a slice cut
away along a random horizontal direction), position noise is added and colours get noise.
Sampling is vectorised over all objects of a scene at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ScanSettings:
    """How a simulated scan looks. Densities in points per square metre of visible surface."""

    density: tuple[float, float] = (250.0, 700.0)  # per-scene density drawn uniformly from this range
    min_points: int = 60  # per object, before occlusion
    max_points: int = 2000  # per object (walls and floors hit this)
    noise: tuple[float, float] = (0.002, 0.008)  # per-scene position noise std, metres
    colour_noise: float = 8.0  # per-point colour noise std, 0-255 units
    p_hole: float = 0.4  # chance an object has an occlusion hole
    p_slice: float = 0.3  # chance an object has a sliced-off part


def triangle_areas_normals(tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For float64 (F, 3, 3) triangles: areas (F,) and unit normals (F, 3)."""
    cross = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    norm = np.linalg.norm(cross, axis=1)
    return norm / 2.0, cross / np.maximum(norm, 1e-12)[:, None]


def simulate_scan(tris: list[np.ndarray], face_colours: list[np.ndarray], walls: list[np.ndarray | None],
                  rng: np.random.Generator, settings: ScanSettings = ScanSettings()) -> list[tuple[np.ndarray, np.ndarray]]:
    """Partial point clouds of several objects.

    Args:
        tris: per object, float64 (F, 3, 3) world triangles (outward-facing).
        face_colours: per object, float64 (F, 3) RGB of each triangle.
        walls: per object, the (2,) outward normal of the wall it backs onto, or None.
    Returns:
        per object (points float32 (N, 3), colours uint8 (N, 3)), N >= 1.
    """
    density = rng.uniform(*settings.density)
    noise = rng.uniform(*settings.noise)
    all_tris, all_cols, weights = [], [], []
    counts = np.zeros(len(tris), dtype=np.int64)
    for i, (t, c, w) in enumerate(zip(tris, face_colours, walls)):
        area, normal = triangle_areas_normals(t)
        visible = normal[:, 2] > -0.5
        if w is not None:
            visible &= normal[:, :2] @ w < 0.5
        if not visible.any():
            visible[:] = True
        area = np.where(visible, area, 0.0)
        counts[i] = int(np.clip(round(density * area.sum()), settings.min_points, settings.max_points))
        all_tris.append(t)
        all_cols.append(c)
        weights.append(area / max(area.sum(), 1e-12))
    tri = np.concatenate(all_tris)
    col = np.concatenate(all_cols)
    offsets = np.cumsum([0] + [len(t) for t in tris])
    # one draw per point: pick a face within its object by inverse CDF of the object's face weights
    cdf = np.concatenate([np.cumsum(w) + k for k, w in enumerate(weights)])
    obj = np.repeat(np.arange(len(tris)), counts)
    u = rng.random(len(obj)) + obj
    face = np.minimum(np.searchsorted(cdf, u, side="right"), offsets[obj + 1] - 1)
    face = np.maximum(face, offsets[obj])
    r1, r2 = rng.random((2, len(obj)))
    s1 = np.sqrt(r1)
    a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]
    pts = (1 - s1)[:, None] * a + (s1 * (1 - r2))[:, None] * b + (s1 * r2)[:, None] * c
    pts += rng.normal(0.0, noise, size=pts.shape)
    rgb = np.clip(col[face] + rng.normal(0.0, settings.colour_noise, size=pts.shape), 0, 255)
    out = []
    start = 0
    for i, n in enumerate(counts):
        p, q = pts[start:start + n], rgb[start:start + n]
        start += n
        keep = np.ones(n, dtype=bool)
        extent = float(np.ptp(p, axis=0).max()) if n > 1 else 0.0
        if rng.random() < settings.p_hole and n > 10:
            centre = p[int(rng.integers(n))]
            keep &= np.linalg.norm(p - centre, axis=1) > rng.uniform(0.1, 0.3) * extent
        if rng.random() < settings.p_slice and n > 10:
            phi = rng.uniform(0, 2 * np.pi)
            proj = p[:, :2] @ np.array([np.cos(phi), np.sin(phi)])
            keep &= proj < np.quantile(proj, rng.uniform(0.7, 0.95))
        if keep.sum() < max(1, n // 2):  # never occlude more than half an object
            keep[:] = True
        out.append((p[keep].astype(np.float32), q[keep].round().astype(np.uint8)))
    return out
