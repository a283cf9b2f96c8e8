"""The sub-scan pair protocol on hand-made box-only and point-cloud scans."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sgalign_client import geometry
from sgalign_client.fragment import Box, Edge, Fragment, Node
from sgalign_server.data.protocol import make_negative_pair, make_pairs, make_subscan_pair, sample_transform, set_seed
from sgalign_server.data.regions import Slab, clip_box


def box_scan(scan_id: str = "grid", n: int = 6) -> Fragment:
    """An n x n grid of boxes, 1 m apart, with a chain of edges."""
    nodes = [Node(id=f"{i}", box=Box(center=(i % n, i // n, 0.5), size=(0.4, 0.3, 1.0), yaw=0.3 * i), label="chair")
             for i in range(n * n)]
    edges = tuple(Edge(f"{i}", f"{i + 1}", "close by") for i in range(n * n - 1))
    return Fragment(nodes=tuple(nodes), edges=edges, attributes={"scan_id": scan_id})


def point_scan(scan_id: str = "pts", n: int = 5, per: int = 200, seed: int = 0) -> Fragment:
    rng = np.random.default_rng(seed)
    nodes = []
    for i in range(n * n):
        c = np.array([i % n, i // n, 0.5])
        pts = c + rng.uniform(-0.3, 0.3, size=(per, 3))
        nodes.append(Node(id=f"{i}", points=pts, colors=rng.integers(0, 255, size=(per, 3)), box=Box.from_points(pts)))
    return Fragment(nodes=tuple(nodes), attributes={"scan_id": scan_id})


def _pair(scan, seed=0, **kw):
    rng = np.random.default_rng(seed)
    for _ in range(50):
        p = make_subscan_pair(scan, rng, **kw)
        if p is not None:
            return p
    raise AssertionError("no pair in 50 tries")


@pytest.mark.parametrize("scan", [box_scan(), point_scan()], ids=["boxes", "points"])
def test_ground_truth_is_the_shared_ids_and_overlap_in_range(scan):
    for seed in range(5):
        p = _pair(scan, seed)
        shared = sorted(set(p.source.node_ids) & set(p.reference.node_ids))
        assert [s for s, _ in p.correspondences] == shared
        assert all(s == r for s, r in p.correspondences)
        assert 0.1 <= p.meta["overlap"] <= 0.9
        assert p.overlap and p.T_ref_from_src.shape == (4, 4)
        assert len(p.source.nodes) < len(scan.nodes) or len(p.reference.nodes) < len(scan.nodes)


def test_true_transform_maps_uncropped_box_centres():
    scan = box_scan()
    checked = 0
    for seed in range(5):
        p = _pair(scan, seed)
        T = p.T_ref_from_src
        assert geometry.is_yaw_only(T) and np.all(np.abs(T[:3, 3]) <= 2.0)
        for s, r in p.correspondences:
            a, b, orig = p.source.node(s).box, p.reference.node(r).box, scan.node(s).box
            if np.allclose(a.size, orig.size) and np.allclose(b.size, orig.size):
                np.testing.assert_allclose(geometry.apply(T, a.center[None])[0], b.center, atol=1e-6)
                dyaw = (b.yaw - a.yaw - geometry.rotation_yaw(T[:3, :3])) % (2 * math.pi)
                assert min(dyaw, 2 * math.pi - dyaw) < 1e-9
                checked += 1
    assert checked > 0


def test_points_are_cropped_to_their_region_and_floor_applies():
    scan = point_scan()
    p = _pair(scan, 1, min_points=50)
    d = np.array(p.meta["direction"])
    for n in p.source.nodes:
        assert (n.points[:, :2].astype(np.float64) @ d <= p.meta["cut_source"] + 1e-5).all()
        assert len(n.points) >= 50 and len(n.colors) == len(n.points)
    T_inv = geometry.invert(p.T_ref_from_src)
    for n in p.reference.nodes:
        back = geometry.apply(T_inv, n.points.astype(np.float64))
        assert (back[:, :2] @ d >= p.meta["cut_reference"] - 1e-4).all()
        assert len(n.points) >= 50


def test_edges_restricted_to_surviving_nodes():
    p = _pair(box_scan(), 2)
    for frag in (p.source, p.reference):
        ids = set(frag.node_ids)
        assert frag.edges and all(e.source in ids and e.target in ids for e in frag.edges)


def test_clip_box_keeps_yaw_and_exact_share():
    box = Box(center=(0, 0, 1), size=(2, 1, 2), yaw=0.0)
    clipped, share = clip_box(box, Slab(np.array([1.0, 0.0]), hi=0.5))
    assert share == pytest.approx(0.75)
    np.testing.assert_allclose(clipped.center, [-0.25, 0, 1])
    np.testing.assert_allclose(clipped.size, [1.5, 1, 2])
    rotated = Box(center=(0, 0, 0), size=(2, 1, 1), yaw=math.pi / 2)  # long side along y now
    clipped, share = clip_box(rotated, Slab(np.array([0.0, 1.0]), lo=0.0))
    assert share == pytest.approx(0.5) and clipped.yaw == rotated.yaw
    np.testing.assert_allclose(clipped.size, [1, 1, 1], atol=1e-12)
    np.testing.assert_allclose(clipped.center, [0, 0.5, 0], atol=1e-12)
    assert clip_box(box, Slab(np.array([1.0, 0.0]), lo=5.0)) == (None, 0.0)


def test_transform_kinds():
    rng = np.random.default_rng(0)
    assert np.array_equal(sample_transform(rng, "identity"), np.eye(4))
    R = sample_transform(rng, "so3")[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="transform"):
        sample_transform(rng, "bogus")
    p = _pair(box_scan(), 0, transform="identity")
    assert np.array_equal(p.T_ref_from_src, np.eye(4))


def test_make_pairs_is_deterministic_and_negatives_mix_scans():
    scans = [box_scan(f"s{i}") for i in range(3)]
    a = make_pairs(scans, 6, seed=7)
    b = make_pairs(list(reversed(scans)), 6, seed=7)
    c = make_pairs(scans, 6, seed=8)
    assert len(a) == 12 and sum(p.overlap for p in a) == 6
    assert [(p.scan_id, p.correspondences, p.source.node_ids) for p in a] == \
        [(p.scan_id, p.correspondences, p.source.node_ids) for p in b]
    assert all(np.array_equal(x.T_ref_from_src, y.T_ref_from_src) for x, y in zip(a[:6], b[:6]))
    assert [p.meta["overlap"] for p in a] != [p.meta["overlap"] for p in c]
    for p in a[6:]:
        assert not p.overlap and p.correspondences == () and p.T_ref_from_src is None
        sa, sb = p.scan_id.split("|")
        assert sa != sb and p.source.attributes["scan_id"] == sa and p.reference.attributes["scan_id"] == sb


def test_noise_and_errors():
    p = _pair(point_scan(), 4, noise=0.01, transform="identity")
    scan = point_scan()
    n = p.source.nodes[0]
    assert not np.array_equal(n.points, scan.node(n.id).points[: len(n.points)])
    with pytest.raises(ValueError, match="two distinct rooms"):
        make_pairs([box_scan()], 2, seed=0)
    with pytest.raises(ValueError, match="two distinct rooms"):  # rescans of one room overlap for real
        make_pairs([box_scan("scene0011_00"), box_scan("scene0011_01")], 2, seed=0)
    with pytest.raises(ValueError, match="scan_b"):
        make_negative_pair(box_scan(), box_scan(), np.random.default_rng(0))
    with pytest.raises(ValueError, match="scan_b"):
        make_negative_pair(box_scan("scene0011_00"), box_scan("scene0011_01"), np.random.default_rng(0))
    mixed = make_pairs([box_scan("scene0011_00"), box_scan("scene0011_01"), box_scan("scene0012_00")], 4, seed=0)
    for p in mixed[4:]:
        assert "scene0012_00" in p.scan_id
    with pytest.raises(ValueError, match="positive pairs"):
        make_pairs([box_scan(n=1), box_scan("b", n=1)], 2, seed=0, max_attempts=10)


def test_derive_letters_are_parsed_and_checked():
    scans = [box_scan("a", n=4).replace(edges=()), box_scan("b", n=4).replace(edges=())]  # S is derived only where absent
    a = make_pairs(scans, 2, seed=0, derive="S,T")
    b = make_pairs(scans, 2, seed=0, derive=["T", "S"])
    assert [p.derived for p in a] == [p.derived for p in b] == [frozenset({"S", "T"})] * 4
    assert all(n.caption for p in a for n in p.source.nodes)
    with pytest.raises(ValueError, match="derive"):
        make_pairs(scans, 1, seed=0, derive="SX")


def test_set_seed_seeds_numpy():
    set_seed(3)
    a = np.random.rand()
    set_seed(3)
    assert np.random.rand() == a


def test_node_order_gives_nothing_away():
    scan = box_scan()
    p = _pair(scan, 0)
    shared = {s for s, _ in p.correspondences}
    src_order = [i for i in p.source.node_ids if i in shared]
    ref_order = [i for i in p.reference.node_ids if i in shared]
    assert sorted(src_order) == sorted(ref_order)
    assert len(shared) < 3 or src_order != ref_order
    orders = {tuple(_pair(scan, s).source.node_ids) for s in range(4)}
    assert any(list(o) != sorted(o, key=int) for o in orders)
    kept = _pair(scan, 0, shuffle=False)
    assert kept.source.node_ids == sorted(kept.source.node_ids, key=int)


def test_clip_box_agrees_with_sampling_for_random_yaws():
    rng = np.random.default_rng(0)
    for _ in range(20):
        box = Box(center=rng.uniform(-1, 1, 3), size=rng.uniform(0.2, 2.0, 3), yaw=float(rng.uniform(0, 2 * math.pi)))
        phi = rng.uniform(0, 2 * math.pi)
        d = np.array([math.cos(phi), math.sin(phi)])
        cut = float(box.center[:2] @ d + rng.uniform(-0.8, 0.8))
        slab = Slab(d, hi=cut)
        local = rng.uniform(-0.5, 0.5, size=(20000, 3)) * box.size
        pts = geometry.apply(geometry.yaw_transform(box.yaw, box.center), local)
        inside = slab.contains(pts)
        clipped, share = clip_box(box, slab)
        assert share == pytest.approx(inside.mean(), abs=0.015)
        if clipped is not None:
            back = geometry.apply(geometry.invert(geometry.yaw_transform(clipped.yaw, clipped.center)), pts[inside])
            assert (np.abs(back) <= clipped.size / 2 + 1e-9).all()
            assert np.prod(clipped.size) <= np.prod(box.size) + 1e-12


@pytest.mark.parametrize("kind", ["random", "so3"])
def test_true_transform_maps_source_points_onto_reference_points(kind):
    scan = point_scan()
    p = _pair(scan, 5, transform=kind)
    checked = 0
    for s, r in p.correspondences:
        a, b = p.source.node(s), p.reference.node(r)
        if len(a.points) == len(b.points) == len(scan.node(s).points):  # uncropped on both sides
            np.testing.assert_allclose(geometry.apply(p.T_ref_from_src, a.points.astype(np.float64)), b.points, atol=1e-5)
            np.testing.assert_array_equal(a.colors, b.colors)
            checked += 1
    assert checked > 0
    if kind == "so3":
        assert not geometry.is_yaw_only(p.T_ref_from_src)


def test_box_noise_differs_between_the_two_sides():
    scan = box_scan()
    noisy = _pair(scan, 0, box_noise=0.02, transform="identity")
    clean = _pair(scan, 0, transform="identity")

    def whole_in_both(p, tol):
        return [(p.source.node(s).box, p.reference.node(r).box) for s, r in p.correspondences
                if all(np.abs(b.size - scan.node(s).box.size).max() <= tol for b in (p.source.node(s).box, p.reference.node(r).box))]

    assert all(np.array_equal(a.center, b.center) for a, b in whole_in_both(clean, 0.0))
    pairs = whole_in_both(noisy, 0.1)
    assert pairs and all(0 < np.abs(a.center - b.center).max() < 0.2 for a, b in pairs)
    assert clean.meta["box_noise"] == 0.0 and noisy.meta["box_noise"] == 0.02
