"""Synthetic scenes: determinism, modalities, geometry consistency, difficulty, protocol on them."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from sgalign_client import geometry
from sgalign_server.data.primitives import Part, model_mesh
from sgalign_server.data.protocol import make_pairs
from sgalign_server.data.scan_simulation import triangle_areas_normals
from sgalign_server.data.synthetic import ROOM_TYPES, generate_scene, generate_scenes


@pytest.fixture(scope="module")
def scenes():
    return generate_scenes(12, seed=5)


def test_deterministic_for_a_seed():
    assert generate_scene(3) == generate_scene(3)
    assert generate_scene(3) != generate_scene(4)
    assert generate_scene(3).attributes["scan_id"] == "synthetic-3"


def test_every_node_has_every_modality(scenes):
    for f in scenes:
        assert 5 + 2 <= len(f.nodes) <= 30
        assert f.modalities == {"P", "M", "S", "T", "R"}
        assert len(f.edges) >= len(f.nodes)
        for n in f.nodes:
            assert {"P", "M", "S", "T"} <= n.modalities, n.id
            assert n.points.dtype == np.float32 and n.colors.dtype == np.uint8 and len(n.points) >= 30
            assert n.label in n.caption
        assert sum(bool(n.referrals) for n in f.nodes) >= 0.8 * len(f.nodes)
        assert "derived" not in f.attributes and f.attributes["generated"] == "M,P,R,S,T"


def test_points_and_mesh_lie_in_the_box(scenes):
    for f in scenes[:4]:
        for n in f.nodes:
            T = geometry.invert(geometry.yaw_transform(n.box.yaw, n.box.center))
            for arr, tol in ((n.points, 0.05), (n.mesh.vertices, 1e-4)):
                local = geometry.apply(T, arr.astype(np.float64))
                assert (np.abs(local) <= n.box.size / 2 + tol).all(), (f.attributes["scan_id"], n.id, n.label)


def test_point_clouds_are_partial_and_noisy(scenes):
    n = max((n for f in scenes for n in f.nodes if n.label == "bed"), key=lambda n: len(n.points), default=None)
    assert n is not None
    # the bed's bottom face (a quarter of its surface) is never seen: only its sides reach down
    bottom = n.box.center[2] - n.box.size[2] / 2
    assert (n.points[:, 2] < bottom + 0.02).mean() < 0.05
    mesh_pts = n.mesh.vertices
    assert not np.isin(n.points, mesh_pts).all()


def test_realistic_difficulty(scenes):
    types = Counter(f.attributes["scene_type"] for f in scenes)
    assert set(types) <= set(ROOM_TYPES) and len(types) >= 3
    repeated = [f for f in scenes if max(Counter(n.label for n in f.nodes if n.label != "wall").values()) >= 2]
    assert len(repeated) >= len(scenes) // 2  # several instances of one class
    rels = {e.relation for f in scenes for e in f.edges}
    assert {"standing on", "close by"} <= rels and ("attached to" in rels or "touching" in rels)


def test_mesh_faces_point_outwards():
    verts, faces, roles = model_mesh([Part((0, 0, 0.5), (1, 2, 1)), Part((3, 0, 0.5), (1, 1, 1), cylinder=True)])
    tris = verts[faces]
    area, normal = triangle_areas_normals(tris)
    centre = np.where((tris.mean(axis=1)[:, 0] < 1.5)[:, None], [0, 0, 0.5], [3, 0, 0.5])
    assert (np.einsum("ij,ij->i", normal, tris.mean(axis=1) - centre) > 0).all()
    box = 2 * (1 * 2 + 1 * 1 + 2 * 1)
    decagon = 0.5 * 10 * 0.25 * math.sin(2 * math.pi / 10)  # radius 0.5
    side = 10 * 2 * 0.5 * math.sin(math.pi / 10) * 1.0
    assert area.sum() == pytest.approx(box + 2 * decagon + side)
    assert (roles == 0).all()


def test_protocol_runs_on_synthetic_scenes(scenes):
    pairs = make_pairs(scenes, 6, seed=0)
    assert len(pairs) == 12
    for p in pairs[:6]:
        assert 0.1 <= p.meta["overlap"] <= 0.9
        assert all(len(n.points) >= 50 for n in p.source.nodes)


def test_parallel_generation_gives_the_same_scenes():
    assert generate_scenes(3, seed=1, workers=2) == generate_scenes(3, seed=1)


def test_symmetric_rooms_mirror_their_furniture():
    f = generate_scene(1, p_symmetric=1.0)
    assert f.attributes["symmetric"] == "1"
    furniture = [n for n in f.nodes if n.label not in ("floor", "wall", "door", "window") and n.box.center[2] < 0.6]
    mirrored = 0
    for n in furniture:
        if n.box.center[0] < -0.1:
            twin = [m for m in furniture if m.label == n.label
                    and np.allclose(m.box.center, n.box.center * [-1, 1, 1], atol=1e-6)]
            if twin:
                mirrored += 1
                np.testing.assert_allclose(np.sort(twin[0].mesh.vertices[:, 0]), np.sort(-n.mesh.vertices[:, 0]), atol=1e-5)
    assert mirrored >= 2
