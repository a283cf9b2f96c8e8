"""Model parts on their own: point sampling and PointNet, structure features and GAT, heads,
masked fusion, losses."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sgalign_client.fragment import Box, Edge, Fragment, Node
from sgalign_client.geometry import apply, transform_fragment, yaw_transform
from sgalign_server.model.fusion import MaskedAttentionFusion, masked_modality_weights
from sgalign_server.model.heads import ProjectionHead
from sgalign_server.model.losses import UncertaintyWeighting, alignment_terms, ial_loss, icl_loss, loss_names
from sgalign_server.model import point_encoder
from sgalign_server.model.point_encoder import (
    PointNet, canonicalize, farthest_point_sample, farthest_point_sample_batch, point_features, sample_mesh_surface,
)
from sgalign_server.model.structure_encoder import StructureGAT, edge_feature_dim, node_feature_dim, structure_inputs


def _cloud(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, 3)) * [1.0, 0.3, 0.5] + [2.0, -1.0, 0.4]).astype(np.float32)


# -- points -------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 64, 300, 20_000])
def test_fps_returns_k_valid_indices_for_any_count(n):
    idx = farthest_point_sample(_cloud(n), 128)
    assert idx.shape == (128,) and idx.min() >= 0 and idx.max() < n
    if n >= 128:
        assert len(np.unique(idx)) == 128


def test_fps_batch_equals_single_and_is_rigid_invariant():
    clouds = [_cloud(500, 1), _cloud(90, 2), _cloud(2000, 3)]
    batch = farthest_point_sample_batch(clouds, 64)
    for c, b in zip(clouds, batch):
        assert np.array_equal(farthest_point_sample(c, 64), b)
    T = yaw_transform(1.3, (5.0, -2.0, 0.3))
    moved = apply(T, clouds[2])
    assert np.array_equal(farthest_point_sample(moved, 64), batch[2])


@pytest.mark.skipif(point_encoder._fpsample is None, reason="fpsample is not installed (the numpy loop is used)")
def test_fps_compiled_equals_the_numpy_loop():
    """The compiled sampler (fpsample) picks the same indices as the numpy loop on clouds without
    exact distance ties: presampled ones, small ones, one equal to k."""
    clouds = [_cloud(n, s) for s, n in enumerate((129, 700, 3000, 20_000, 64, 128))]
    fast = farthest_point_sample_batch(clouds, 128, presample=8192)
    slow = farthest_point_sample_batch(clouds, 128, presample=8192, compiled=False)
    for f, s in zip(fast, slow):
        np.testing.assert_array_equal(f, s)


@pytest.mark.skipif(point_encoder._fpsample is None, reason="fpsample is not installed (the numpy loop is used)")
def test_fps_compiled_equals_the_numpy_loop_on_real_objects():
    from shared_data import data_path

    from sgalign_client.io.scannet import load_scannet_points

    scan = load_scannet_points(data_path("scannet-scene0000", "scene0000_00.npz"),
                               data_path("scannet-layouts", "train", "scene0000_00.json"))
    clouds = [n.points for n in scan.nodes if n.points is not None][:20]
    for f, s in zip(farthest_point_sample_batch(clouds, 512), farthest_point_sample_batch(clouds, 512, compiled=False)):
        np.testing.assert_array_equal(f, s)


@pytest.mark.skipif(point_encoder._fpsample is None, reason="fpsample is not installed (the numpy loop is used)")
def test_fps_bucket_sampler_or_its_fallback_equals_the_plain_sampler():
    """The compiled path tries fpsample's bucket sampler first (its start point read back off the
    result) and falls back to the plain one. On the objects of ten generated rooms (one floor
    takes the fallback) and on random clouds in many shapes, every result equals the plain
    sampler from the same start."""
    from sgalign_server.data.synthetic import generate_scenes
    from sgalign_server.model.point_encoder import _fps_bucket, _fps_compiled, _presample

    clouds = [n.points[_presample(len(n.points), 8192)] for sc in generate_scenes(10, 5) for n in sc.nodes
              if n.points is not None and len(n.points) > 512]
    for s in range(40):
        rng = np.random.default_rng(s)
        clouds.append((rng.normal(size=(513 + 37 * s, 3)) * rng.uniform(0.1, 2.0, 3)).astype(np.float32))
    hits = misses = 0
    for cloud in clouds:
        pts = cloud.astype(np.float64) - cloud.astype(np.float64).mean(axis=0)
        start = int(np.argmax(np.einsum("ij,ij->i", pts, pts)))
        plain = point_encoder._fpsample.fps_sampling(np.ascontiguousarray(pts, dtype=np.float32), 512, start_idx=start)
        np.testing.assert_array_equal(_fps_compiled(cloud, 512), plain)
        if _fps_bucket(pts, start, 512) is None:
            misses += 1
        else:
            hits += 1
    assert hits >= 0.9 * len(clouds) and misses >= 1, (hits, misses)


@pytest.mark.skipif(point_encoder._fpsample is None, reason="fpsample is not installed (the numpy loop is used)")
def test_fps_compiled_is_farthest_point_sampling_on_a_voxel_grid():
    """On a voxel grid distances tie exactly and the samplers may break ties differently; the
    result is still farthest point sampling: every point taken is at the largest distance from
    those taken before it, starting from the point farthest from the centroid."""
    rng = np.random.default_rng(5)
    cloud = np.unique(np.round(rng.normal(size=(5000, 3)) * [0.6, 0.3, 0.4] / 0.02) * 0.02, axis=0).astype(np.float32)
    idx = farthest_point_sample(cloud, 512)
    pts = cloud.astype(np.float64) - cloud.astype(np.float64).mean(axis=0)
    assert len(cloud) > 1000 and len(np.unique(idx)) == 512
    assert np.isclose(np.linalg.norm(pts[idx[0]]), np.linalg.norm(pts, axis=1).max())
    q = pts.astype(np.float32).astype(np.float64)  # the samplers' float32 coordinates
    d = np.full(len(q), np.inf)
    for i in range(1, 512):
        d = np.minimum(d, ((q - q[idx[i - 1]]) ** 2).sum(axis=1))
        assert d[idx[i]] >= d.max() - 1e-6


def test_fps_rejects_empty_cloud():
    with pytest.raises(ValueError):
        farthest_point_sample(np.zeros((0, 3), np.float32), 8)


def test_canonicalize_is_centred_unit_and_yaw_invariant():
    pts = _cloud(400)
    a, lr = canonicalize(pts)
    assert np.allclose(a.mean(axis=0), 0, atol=1e-5)
    assert math.isclose(float(np.linalg.norm(a, axis=1).max()), 1.0, rel_tol=1e-5)
    b, lr2 = canonicalize(apply(yaw_transform(2.2, (1, 2, 3)), pts))
    assert np.allclose(a, b, atol=1e-4) and math.isclose(lr, lr2, rel_tol=1e-6)


def test_mesh_sampling_is_on_the_surface_and_deterministic():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    f = np.array([[0, 1, 2], [0, 1, 3]], np.int32)
    s = sample_mesh_surface(v, f, 2048)
    assert s.shape == (2048, 3)
    assert np.all((np.abs(s[:, 2]) < 1e-6) | (np.abs(s[:, 1]) < 1e-6))  # on one of the two faces
    assert np.array_equal(s, sample_mesh_surface(v, f, 2048))


def test_pointnet_shapes_and_empty_batch():
    net = PointNet((16, 32))
    feat, lr = point_features(_cloud(100), None, 64)
    out = net(torch.from_numpy(feat)[None], torch.tensor([lr]))
    assert out.shape == (1, 33)
    assert net(torch.zeros(0, 64, 7), torch.zeros(0)).shape == (0, 33)


# -- structure ---------------------------------------------------------------------------------
def _boxes_fragment(with_edges: bool = True) -> Fragment:
    rng = np.random.default_rng(0)
    nodes = [Node(id=f"o{i}", box=Box(center=rng.uniform(-2, 2, 3) + [0, 0, 2], size=rng.uniform(0.2, 1.0, 3),
                                      yaw=float(rng.uniform(0, 3))), attributes={"rgb": "10,20,30"}) for i in range(6)]
    edges = (Edge("o0", "o1", "standing on"), Edge("o2", "o1", "close by"), Edge("o3", "o4", "attached to")) if with_edges else ()
    return Fragment(nodes=tuple(nodes), edges=edges)


def test_structure_features_are_rigid_invariant():
    f = _boxes_fragment()
    a = structure_inputs(f)
    b = structure_inputs(transform_fragment(yaw_transform(0.7, (3, -1, 0.5)), f))
    for x, y in zip(a, b):
        assert np.allclose(x, y, atol=1e-5)
    assert a[1].shape == (6, node_feature_dim(4, 16)) and a[2].shape == (2, 6) and a[3].shape == (6, edge_feature_dim(16))


def test_structure_edge_features_by_hand():
    """Both directions of every edge between boxed nodes, in edge order; an edge to a node without
    a box counts in the relation and degree features only."""
    from sgalign_server.model.structure_encoder import relation_bucket

    f = _boxes_fragment()
    f = f.replace(nodes=f.nodes + (Node(id="t", caption="a lamp"),), edges=f.edges + (Edge("o5", "t", "near"),))
    s_index, feats, ei, ea = structure_inputs(f, knn=4, buckets=16)
    assert ei.tolist() == [[0, 1, 2, 1, 3, 4], [1, 0, 1, 2, 4, 3]]
    c = np.stack([n.box.center for n in f.nodes[:6]])
    for k, (u, v) in enumerate(ei.T):
        d = c[v] - c[u]
        e = f.edges[k // 2]
        assert ea[k, relation_bucket(e.relation, 16)] == 1.0 and ea[k, :16].sum() == 1.0
        assert ea[k, 16] == (1.0 if k % 2 == 0 else 0.0)  # direction flag: source -> target first
        assert np.allclose(ea[k, 17:], [np.hypot(d[0], d[1]), d[2], np.linalg.norm(d)], atol=1e-6)
    o = 9 + 3 * 4
    deg_out, deg_in = np.expm1(feats[:, o]), np.expm1(feats[:, o + 1])
    assert np.allclose(deg_out, [1, 0, 1, 1, 0, 1]) and np.allclose(deg_in, [0, 2, 0, 0, 1, 0])
    assert np.allclose(feats[1, o + 2], np.mean([np.hypot(*(c[0] - c[1])[:2]), np.hypot(*(c[2] - c[1])[:2])]), atol=1e-6)
    assert s_index.tolist() == list(range(6)) and feats[5, o + 2] == 0.0  # its only edge ends at no box


def test_structure_without_boxes_or_edges():
    empty = Fragment(nodes=(Node(id="t", caption="a chair"),))
    s_index, feats, ei, ea = structure_inputs(empty)
    assert s_index.shape == (0,) and feats.shape[0] == 0 and ei.shape == (2, 0)
    s_index, feats, ei, ea = structure_inputs(_boxes_fragment(with_edges=False))
    gat = StructureGAT(feats.shape[1], ea.shape[1], hidden=32, heads=2)
    out = gat(torch.from_numpy(feats), torch.from_numpy(ei), torch.from_numpy(ea))
    assert out.shape == (6, 32) and torch.isfinite(out).all()
    assert gat(torch.zeros(0, feats.shape[1]), torch.zeros(2, 0, dtype=torch.long), torch.zeros(0, ea.shape[1])).shape == (0, 32)


def test_structure_gat_adds_the_self_loops_each_gatconv_would_add():
    """StructureGAT adds the self-loops once for both layers (their edge features the mean of each
    node's incoming ones): the same numbers as GATConvs adding their own, bit for bit, with an
    isolated node and an input self-loop in the graph, and with no edges at all."""
    from torch_geometric.nn import GATConv

    torch.manual_seed(0)
    gat = StructureGAT(7, 4, hidden=16, heads=2).eval()
    reference = [GATConv(16, 16, heads=2, concat=False, edge_dim=4) for _ in range(2)]
    for own, ref in zip((gat.gat1, gat.gat2), reference):
        ref.load_state_dict(own.state_dict())
        ref.eval()
    x = torch.randn(5, 7)
    for edges in ([[0, 1, 1, 2, 3], [1, 0, 2, 2, 0]], [[], []]):  # 2 -> 2 a self-loop, node 4 isolated
        ei = torch.tensor(edges, dtype=torch.long).reshape(2, -1)
        ea = torch.randn(ei.shape[1], 4)
        with torch.no_grad():
            h0 = gat.inp(x)
            h1 = h0 + gat.act(reference[0](h0, ei, ea))
            expected = h1 + reference[1](gat.act(h1), ei, ea)
            assert torch.equal(gat(x, ei, ea), expected)


# -- heads, fusion --------------------------------------------------------------------------------
def test_projection_head_unit_rows():
    out = ProjectionHead(10, 16, 8)(torch.randn(5, 10))
    assert out.shape == (5, 8) and torch.allclose(out.norm(dim=1), torch.ones(5), atol=1e-5)


def test_masked_weights_renormalise_over_present_modalities():
    w = torch.tensor([0.0, 1.0, 2.0, 0.5, -1.0])
    mask = torch.tensor([[True] * 5, [False, False, True, False, False], [True, False, False, True, False], [False] * 5])
    a = masked_modality_weights(w, mask)
    assert torch.allclose(a[:3].sum(1), torch.ones(3)) and float(a[3].sum()) == 0.0
    assert float(a[1, 2]) == 1.0 and float(a[2, 1]) == 0.0


def test_fusion_ignores_missing_rows_any_subset():
    torch.manual_seed(0)
    fusion = MaskedAttentionFusion(5, 8, 16)
    phis = torch.nn.functional.normalize(torch.randn(1, 5, 8), dim=-1)
    for mask_bits in range(1, 32):
        mask = torch.tensor([[bool(mask_bits >> k & 1) for k in range(5)]])
        garbage = phis.clone()
        garbage[~mask] = 100.0  # whatever sits in an absent modality's row must not matter
        with torch.no_grad():
            out, _ = fusion(phis, mask)
            out2, _ = fusion(garbage, mask)
        assert torch.allclose(out, out2, atol=1e-6) and math.isclose(float(out.norm()), 1.0, rel_tol=1e-5)


# -- losses ------------------------------------------------------------------------------------
def test_icl_is_low_for_perfect_matches_and_high_for_swaps():
    e = torch.nn.functional.normalize(torch.randn(6, 16), dim=1)
    anchors = torch.tensor([[0, 0], [1, 1], [2, 2]])
    good = icl_loss(e, e.clone(), anchors)
    swapped = icl_loss(e, e[[1, 0, 2, 3, 4, 5]], anchors)
    assert float(good) < float(swapped)
    assert icl_loss(e, e, torch.zeros(0, 2, dtype=torch.long)) is None


def test_ial_is_zero_when_modality_equals_joint_and_uses_log_probabilities():
    e = torch.nn.functional.normalize(torch.randn(5, 8), dim=1)
    valid = torch.ones(5, dtype=torch.bool)
    anchors = torch.tensor([[0, 0], [1, 1]])
    assert abs(float(ial_loss(e, e, e, e, anchors, valid, valid))) < 1e-6
    other = torch.nn.functional.normalize(torch.randn(5, 8), dim=1)
    assert float(ial_loss(other, other, e, e, anchors, valid, valid)) > 0  # a true KL is >= 0


def test_uncertainty_weighting_skips_missing_terms():
    w = UncertaintyWeighting(["a", "b"])
    total = w({"a": torch.tensor(2.0), "b": None})
    assert math.isclose(float(total), 2.0)


def _outputs(phis: torch.Tensor, mask: torch.Tensor) -> dict:
    return {"phis": phis, "mask": mask, "joint": torch.nn.functional.normalize(phis.sum(1), dim=1)}


def test_cross_modal_term_is_low_when_m_lands_on_p():
    n, d = 6, 16
    anchors = torch.stack([torch.arange(n), torch.arange(n)], dim=1)
    mods = ("P", "M", "S", "T", "R")
    mask = torch.zeros(n, 5, dtype=torch.bool)
    mask[:, :2] = True  # P and M on both sides
    p = torch.nn.functional.normalize(torch.randn(n, d), dim=1)
    m_far = torch.nn.functional.normalize(torch.randn(n, d), dim=1)
    phis = lambda pp, mm: torch.cat([pp[:, None], mm[:, None], torch.zeros(n, 3, d)], dim=1)
    cross = (("P", "M"),)
    assert "icl_PM" not in loss_names(mods)  # outside the uncertainty weighting
    aligned = alignment_terms(_outputs(phis(p, p), mask), _outputs(phis(p, p), mask), anchors, mods, 0.1, 1.0, cross=cross)
    apart = alignment_terms(_outputs(phis(p, m_far), mask), _outputs(phis(p, m_far), mask), anchors, mods, 0.1, 1.0, cross=cross)
    assert float(aligned["icl_PM"]) < float(apart["icl_PM"])
    # the per-modality terms do not see the cross term's pairing: P vs P is perfect in both
    assert torch.allclose(aligned["icl_P"], apart["icl_P"])
    assert "icl_PM" not in alignment_terms(_outputs(phis(p, p), mask), _outputs(phis(p, p), mask), anchors, mods, 0.1, 1.0)
    # without M on either side the term is absent
    no_m = mask.clone()
    no_m[:, 1] = False
    none = alignment_terms(_outputs(phis(p, p), no_m), _outputs(phis(p, p), no_m), anchors, mods, 0.1, 1.0, cross=cross)
    assert none["icl_PM"] is None


def _pm_sides(n: int = 6, d: int = 16):
    """Two sides of ``n`` anchored nodes with only P and M: (anchors, modalities, mask, sides), each
    side (P (n, d), M (n, d), phis (n, 5, d)) with P and M leaves that take gradients."""
    anchors = torch.stack([torch.arange(n), torch.arange(n)], dim=1)
    mods = ("P", "M", "S", "T", "R")
    mask = torch.zeros(n, 5, dtype=torch.bool)
    mask[:, :2] = True
    sides = []
    for _ in range(2):
        p = torch.nn.functional.normalize(torch.randn(n, d), dim=1).requires_grad_()
        m = torch.nn.functional.normalize(torch.randn(n, d), dim=1).requires_grad_()
        sides.append((p, m, torch.cat([p[:, None], m[:, None], torch.zeros(n, 3, d)], dim=1)))
    return anchors, mods, mask, sides


def test_cross_modal_term_moves_m_towards_p_and_leaves_p_alone():
    anchors, mods, mask, sides = _pm_sides()
    terms = alignment_terms(_outputs(sides[0][2], mask), _outputs(sides[1][2], mask), anchors, mods, 0.1, 1.0,
                            cross=(("P", "M"),))
    terms["icl_PM"].backward()
    for p, m, _ in sides:
        assert p.grad is None or float(p.grad.abs().max()) == 0.0
        assert float(m.grad.abs().max()) > 0


def test_icl_extra_negatives_from_other_scenes_raise_the_loss():
    e = torch.nn.functional.normalize(torch.randn(6, 16), dim=1)
    anchors = torch.tensor([[0, 0], [1, 1]])
    base = icl_loss(e, e.clone(), anchors)
    far = icl_loss(e, e.clone(), anchors, extra=-e[:2])
    near = icl_loss(e, e.clone(), anchors, extra=e[:2].clone())  # a look-alike in another scene
    assert float(far) < float(near) and float(base) <= float(near)


def test_batched_mesh_sampling_equals_one_mesh_at_a_time():
    from sgalign_server.model.point_encoder import sample_mesh_surfaces

    rng = np.random.default_rng(3)
    meshes = []
    for nf in (2, 12, 40):
        v = rng.normal(size=(nf + 2, 3)).astype(np.float32)
        f = np.stack([rng.choice(nf + 2, 3, replace=False) for _ in range(nf)]).astype(np.int32)
        meshes.append((v, f))
    meshes.append((np.zeros((3, 3), np.float32), np.array([[0, 1, 2]], np.int32)))  # zero area
    meshes.append((rng.normal(size=(5, 3)).astype(np.float32), np.zeros((0, 3), np.int32)))  # no faces
    batch = sample_mesh_surfaces(meshes, 256)
    for (v, f), b in zip(meshes, batch):
        assert np.array_equal(sample_mesh_surface(v, f, 256), b)


def test_batched_canonicalisation_equals_one_object_at_a_time():
    from sgalign_server.model.point_encoder import canonicalize_batch, point_features_batch

    clouds = np.stack([_cloud(128, s) for s in range(4)])
    xyz, log_r = canonicalize_batch(clouds)
    for c, a, lr in zip(clouds, xyz, log_r):
        b, lr1 = canonicalize(c)
        assert np.allclose(a, b, atol=1e-6) and math.isclose(float(lr), lr1, rel_tol=1e-9)
    colors = np.full((4, 128, 3), 255, np.uint8)
    feat, _ = point_features_batch(clouds, colors)
    assert feat.shape == (4, 128, 7) and np.all(feat[..., 3:] == 1.0)


def test_pointnet_inference_path_equals_the_training_path():
    torch.manual_seed(0)
    net = PointNet((32, 64)).eval()
    x, lr = torch.randn(5, 300, 7), torch.randn(5)
    with_grad = net(x, lr)  # autograd on: the plain Sequential + max
    with torch.no_grad():
        fast = net(x, lr)  # bias after the max, ReLU in place
    assert torch.allclose(with_grad, fast, atol=1e-6)


def _reference_mesh_sample(vertices, faces, k):
    """The original one-mesh sampler (Generator.choice by area, folded barycentric draws)."""
    v = vertices.astype(np.float64)
    if faces.shape[0] == 0:
        return v[np.resize(np.arange(v.shape[0]), k)].astype(np.float32)
    tri = v[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = area.sum()
    rng = np.random.default_rng(faces.shape[0])
    if not np.isfinite(total) or total <= 0:
        return v[np.resize(np.arange(v.shape[0]), k)].astype(np.float32)
    f = rng.choice(faces.shape[0], size=k, p=area / total)
    u, w = rng.random(k), rng.random(k)
    flip = u + w > 1
    u[flip], w[flip] = 1 - u[flip], 1 - w[flip]
    t = tri[f]
    return (t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + w[:, None] * (t[:, 2] - t[:, 0])).astype(np.float32)


def test_mesh_sampling_is_bit_identical_to_the_original_sampler():
    from sgalign_server.model.point_encoder import sample_mesh_surfaces

    rng = np.random.default_rng(5)
    meshes = []
    for nf in (1, 2, 12, 12, 40, 700, 9000):  # two meshes share a face count, hence their draws
        v = (rng.normal(size=(nf + 2, 3)) * rng.uniform(0.1, 5) + rng.normal(size=3) * 20).astype(np.float32)
        f = rng.integers(0, nf + 2, (nf, 3)).astype(np.int32)
        meshes.append((v, f))
    meshes.append((np.zeros((3, 3), np.float32), np.array([[0, 1, 2]], np.int32)))  # zero area
    meshes.append((rng.normal(size=(5, 3)).astype(np.float32), np.zeros((0, 3), np.int32)))  # no faces
    for k in (1, 5, 2048, 20_000):  # 20k points span several pieces of the per-point arithmetic
        batch = sample_mesh_surfaces(meshes, k)
        for (v, f), b in zip(meshes, batch):
            assert np.array_equal(_reference_mesh_sample(v, f, k), b)


def test_canonical_centre_is_the_numpy_mean_bit_for_bit():
    from sgalign_server.model.point_encoder import canonicalize_batch

    rng = np.random.default_rng(7)
    for b, k in ((1, 1), (3, 7), (5, 512), (2, 2048), (1, 5000)):
        pts = (rng.normal(size=(b, k, 3)) * 3 + rng.normal(size=3) * 40).astype(np.float32)
        p = pts.astype(np.float64)
        mean = p.mean(axis=1, keepdims=True)
        xyz, log_r = canonicalize_batch(pts, yaw_canonical=False)
        c = p - mean
        r = np.sqrt(np.einsum("bki,bki->bk", c, c).max(axis=1))  # the rest as canonicalize_batch does it
        assert np.array_equal(xyz, (c / np.where(r > 1e-9, r, 1.0)[:, None, None]).astype(np.float32))
        assert np.array_equal(log_r, np.log(np.maximum(r, 1e-4)))


@pytest.mark.parametrize("chunk_points", [1, 300, 700, 10**6])
def test_pointnet_inference_groups_give_the_training_path_result(chunk_points):
    torch.manual_seed(0)
    net = PointNet((32, 64)).eval()
    x, lr = torch.randn(7, 300, 7), torch.randn(7)
    with_grad = net.mlp(x).amax(dim=1)
    with torch.inference_mode():
        grouped = net._pooled_inference(x, chunk_points=chunk_points)  # 1, 1, 2 or all 7 objects a group
        one_group = net._pooled_inference(x, chunk_points=10**6)
    assert torch.allclose(with_grad, grouped, atol=1e-6)
    assert torch.allclose(grouped, one_group, atol=1e-6)


def _turned(x: torch.Tensor, quarter_turns: int) -> torch.Tensor:
    """``x`` (B, K, 7) turned about +z by ``quarter_turns`` x 90 degrees (channels 0, 1: x, y)."""
    out = x.clone()
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][quarter_turns % 4]
    out[..., 0], out[..., 1] = c * x[..., 0] - s * x[..., 1], s * x[..., 0] + c * x[..., 1]
    return out


@pytest.mark.parametrize("turns", [2, 4])
def test_pointnet_yaw_turns_make_it_blind_to_the_canonical_frames_choice(turns):
    torch.manual_seed(0)
    net = PointNet((32, 64), yaw_turns=turns).eval()
    plain = PointNet((32, 64)).eval()
    plain.load_state_dict(net.state_dict())  # the option adds no weights
    x, lr = torch.randn(5, 200, 7), torch.randn(5)
    with torch.inference_mode():
        base = net(x, lr)
        blind_to = [2] if turns == 2 else [1, 2, 3]  # quarter turns the features may not see
        for q in blind_to:
            assert torch.allclose(net(_turned(x, q), lr), base, atol=1e-5)
        if turns == 2:  # a quarter turn is not a choice PCA makes between signs: it is seen
            assert not torch.allclose(net(_turned(x, 1), lr), base, atol=1e-3)
        # the mean of the plain network's features over the turns, the log radius appended as before
        expected = torch.stack([plain(_turned(x, q), lr) for q in range(0, 4, 4 // turns)]).mean(0)
        assert torch.allclose(base, expected, atol=1e-5)
        assert torch.equal(base[:, -1], lr)
    with_grad = net(x, lr)  # the training path (autograd on) computes the same features
    assert torch.allclose(with_grad, base, atol=1e-5)


def test_pointnet_yaw_turns_other_than_1_2_4_are_refused():
    with pytest.raises(ValueError, match="yaw_turns"):
        PointNet((32, 64), yaw_turns=3)


def test_icl_twins_of_the_partner_are_no_negatives():
    torch.manual_seed(0)
    src = torch.nn.functional.normalize(torch.randn(3, 16), dim=1)
    ref = torch.nn.functional.normalize(torch.randn(3, 16), dim=1)
    ref[2] = ref[1]  # reference nodes 1 and 2: one mesh twice (twin chairs)
    anchors = torch.tensor([[1, 1]])
    groups = (torch.tensor([-1, 7, -1]), torch.tensor([-1, 7, 7]))
    with_twin = icl_loss(src, ref, anchors)
    masked = icl_loss(src, ref, anchors, src_group=groups[0], ref_group=groups[1])
    # the same as leaving the twin out of the reference altogether
    without = icl_loss(src, ref[:2], anchors)
    assert torch.allclose(masked, without) and float(masked) < float(with_twin)
    # nodes without a group (-1) are negatives as before
    ungrouped = (torch.full((3,), -1), torch.full((3,), -1))
    assert torch.allclose(icl_loss(src, ref, anchors, src_group=ungrouped[0], ref_group=ungrouped[1]), with_twin)


def test_cross_modal_term_without_fixed_side_trains_both_and_masks_twins():
    torch.manual_seed(1)
    anchors, mods, mask, sides = _pm_sides()
    outs = [_outputs(s[2], mask) for s in sides]
    terms = alignment_terms(*outs, anchors, mods, 0.1, 1.0, cross=(("P", "M"),), cross_fixed=False)
    terms["icl_PM"].backward()
    assert all(float(p.grad.abs().max()) > 0 and float(m.grad.abs().max()) > 0 for p, m, _ in sides)
    twins = (torch.tensor([0, 0, 1, 2, 3, 4]), torch.tensor([0, 0, 1, 2, 3, 4]))  # nodes 0 and 1: one mesh
    plain = alignment_terms(*outs, anchors, mods, 0.1, 1.0, cross=(("P", "M"),))
    masked = alignment_terms(*outs, anchors, mods, 0.1, 1.0, cross=(("P", "M"),), twins=twins)
    assert float(masked["icl_PM"]) < float(plain["icl_PM"]) and float(masked["icl_M"]) < float(plain["icl_M"])
    assert torch.allclose(masked["icl_P"], plain["icl_P"]) and torch.allclose(masked["icl_joint"], plain["icl_joint"])


def test_context_features_are_rigid_invariant_and_agree_between_a_scan_and_its_mesh():
    """The P / M context (bottom and top above the fragment's floor, log extents) does not move
    with a rotation about +z and a translation of the whole fragment, and an object's partial-free
    scan and its mesh give the same heights."""
    from sgalign_client.fragment import Box, Fragment, Mesh, Node
    from sgalign_client.geometry import transform_fragment, yaw_transform
    from sgalign_server.model.point_encoder import context_features, fragment_floor

    corners = np.array([[x, y, z] for x in (0.0, 1.2) for y in (0.0, 0.5) for z in (0.4, 1.1)])
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    pts = np.random.default_rng(0).random((400, 3)) * [1.2, 0.5, 0.7] + [0, 0, 0.4]
    frag = Fragment(nodes=(Node(id="floor", box=Box(center=[0, 0, -0.05], size=[5, 5, 0.1])),
                           Node(id="obj", points=pts.astype(np.float32), mesh=Mesh(vertices=corners, faces=faces))))
    moved = transform_fragment(yaw_transform(2.1, (3.0, -1.0, 0.7)), frag)
    for f in (frag, moved):
        floor = fragment_floor(f.nodes)
        node = f.nodes[1]
        p, m = context_features([node.points, node.mesh.vertices], floor)
        np.testing.assert_allclose(p[:2], [0.5, 1.2], atol=0.01)  # bottom and top above the floor's bottom
        np.testing.assert_allclose(m, [0.5, 1.2, np.log(1.2), np.log(0.5), np.log(0.7)], atol=1e-5)
        np.testing.assert_allclose(p[2:], m[2:], atol=0.06)  # log extents: PCA axes of the samples tilt a little
