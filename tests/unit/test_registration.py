"""RANSAC + refit + ICP registration recovers known transforms despite outliers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sgalign_client.geometry import rotation_error_deg, yaw_transform
from sgalign_server.matching.registration import (
    RegistrationConfig,
    fit_rigid,
    icp_refine,
    ransac_register,
    register_matches,
)


def apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def scene(n: int = 30, seed: int = 1) -> np.ndarray:
    return np.random.default_rng(seed).uniform([-3, -3, 0], [3, 3, 2], size=(n, 3))


@pytest.mark.parametrize("mode", ["yaw", "se3"])
def test_fit_rigid_exact(mode):
    p = scene(10)
    T = yaw_transform(2.0, (0.3, -1.0, 0.5))
    if mode == "se3":
        T[:3, :3] = Rotation.from_euler("xyz", [0.4, -0.7, 2.0]).as_matrix()
    np.testing.assert_allclose(fit_rigid(p, apply(T, p), mode=mode), T, atol=1e-9)


def test_yaw_ransac_recovers_transform_with_30_percent_outliers():
    rng = np.random.default_rng(5)
    src = scene(30)
    T = yaw_transform(1.1, (0.5, -1.2, 0.3))
    ref = apply(T, src) + rng.normal(0, 0.02, src.shape)
    outliers = np.arange(0, 30, 3)  # 10 wrong matches
    ref[outliers] = rng.uniform(-3, 3, (len(outliers), 3))
    reg = ransac_register(src, ref, RegistrationConfig(mode="yaw"))
    assert reg is not None
    assert rotation_error_deg(reg.T[:3, :3], T[:3, :3]) < 1.0
    assert np.linalg.norm(reg.T[:3, 3] - T[:3, 3]) < 0.05
    assert set(reg.inliers.tolist()) == set(range(30)) - set(outliers.tolist())
    assert reg.rmse < 0.06 and 0.6 < reg.confidence <= 1.0
    assert reg.residuals.shape == (30,)


def test_se3_ransac_recovers_a_tilted_transform():
    rng = np.random.default_rng(7)
    src = scene(25, seed=2)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [0.6, -0.4, 2.5]).as_matrix()
    T[:3, 3] = [1.0, 0.5, -0.7]
    ref = apply(T, src) + rng.normal(0, 0.01, src.shape)
    ref[:6] = rng.uniform(-3, 3, (6, 3))
    reg = ransac_register(src, ref, RegistrationConfig(mode="se3"))
    assert reg is not None
    assert rotation_error_deg(reg.T[:3, :3], T[:3, :3]) < 1.0
    assert set(range(6, 25)) <= set(reg.inliers.tolist())
    # The yaw model cannot explain a tilt: far fewer inliers.
    yaw_only = ransac_register(src, ref, RegistrationConfig(mode="yaw"))
    assert yaw_only is None or len(yaw_only.inliers) < len(reg.inliers)


def test_deterministic_for_a_seed_and_none_when_inconsistent():
    rng = np.random.default_rng(0)
    src, ref = scene(60), scene(60, seed=9)  # unrelated point sets, random draws (C(60,2) > 500)
    cfg = RegistrationConfig(seed=3, min_inliers=6)
    a, b = ransac_register(src, ref, cfg), ransac_register(src, ref, cfg)
    assert (a is None and b is None) or np.array_equal(a.T, b.T)
    assert ransac_register(src[:2], ref[:2], RegistrationConfig(min_inliers=3)) is None
    far = rng.uniform(-50, 50, (5, 3))
    assert ransac_register(scene(5), far, RegistrationConfig(inlier_threshold=0.05)) is None


def test_register_matches_uses_indices_and_icp_refines_on_points():
    rng = np.random.default_rng(11)
    T = yaw_transform(-0.8, (1.5, 0.2, 0.0))
    # Objects: point blobs; their centroids are shifted on the reference side (partial views), so
    # the centroid-only fit is off and ICP on the points must fix it.
    clouds = [c + rng.normal(0, 0.15, (300, 3)) for c in scene(8, seed=4)]
    ref_clouds = [apply(T, c) for c in clouds]
    src_c = np.array([c.mean(axis=0) for c in clouds])
    ref_c = np.array([c.mean(axis=0) for c in ref_clouds]) + rng.normal(0, 0.08, (8, 3))
    matches = np.array([[i, 7 - i] for i in range(8)])  # reference listed in reverse order
    ref_c_rev, ref_clouds_rev = ref_c[::-1], ref_clouds[::-1]
    no_icp = register_matches(src_c, ref_c_rev, matches, config=RegistrationConfig(icp=False))
    with_icp = register_matches(src_c, ref_c_rev, matches, src_points=clouds, ref_points=ref_clouds_rev)
    assert no_icp is not None and with_icp is not None
    err = lambda reg: np.linalg.norm(apply(reg.T, src_c) - apply(T, src_c), axis=1).mean()  # noqa: E731
    assert err(with_icp) < 0.02
    assert err(with_icp) < err(no_icp)
    refined = icp_refine(no_icp.T, np.concatenate(clouds), np.concatenate(ref_clouds))
    assert rotation_error_deg(refined[:3, :3], T[:3, :3]) < 0.5
    assert register_matches(src_c, ref_c, np.zeros((0, 2))) is None


def test_icp_schedule_equals_one_call_per_distance():
    """A coarse-to-fine schedule runs on one k-d tree and one subsample: the same transform, to
    the bit, as one call per distance starting where the previous ended."""
    import dataclasses

    rng = np.random.default_rng(3)
    q = rng.uniform(-1, 1, (3000, 3))
    T = yaw_transform(0.05, [0.08, -0.05, 0.0])
    p = (q - T[:3, 3]) @ T[:3, :3] + rng.normal(0, 0.003, q.shape)  # q = T p (+ noise)
    cfg = RegistrationConfig(icp_max_points=1500, icp_iterations=10)
    one = np.eye(4)
    for d in (0.3, 0.1):
        one = icp_refine(one, p, q, dataclasses.replace(cfg, icp_max_distance=d))
    both = icp_refine(np.eye(4), p, q, cfg, distances=(0.3, 0.1))
    assert np.array_equal(one, both)
    assert np.abs(both - T).max() < 0.01
