"""Clustering and fusion of a map's nodes; the incremental merge state on generated scenarios."""

from __future__ import annotations

import numpy as np
import pytest

from sgalign_client.fragment import Box, Edge, Fragment, Node
from sgalign_client.geometry import invert, transform_fragment, yaw_transform
from sgalign_server.data.scenarios import cut_scenario
from sgalign_server.data.synthetic import generate_scenes
from sgalign_server.matching.baseline import BaselineEncoder
from sgalign_server.matching.global_map import MapState
from sgalign_server.matching.merge import NodeLink, NodeRef, build_unified_graph, cluster_nodes, voxel_downsample


def L(a: str, i: int, b: str, j: int, s: float) -> NodeLink:
    return NodeLink(NodeRef(a, i), NodeRef(b, j), s)


def test_a_cluster_never_holds_two_nodes_of_one_fragment_the_stronger_link_wins():
    # a0-b0 (0.9) and b0-a1 (0.8): a1 would join a0's fragment in one cluster -> refused
    clusters = cluster_nodes({"a": 2, "b": 1}, [L("b", 0, "a", 1, 0.8), L("a", 0, "b", 0, 0.9)])
    assert clusters == [(NodeRef("a", 0), NodeRef("b", 0)), (NodeRef("a", 1),)]
    # transitively too: a0-b0, b0-c0, c0-a1 would chain a0 and a1
    clusters = cluster_nodes({"a": 2, "b": 1, "c": 1},
                             [L("a", 0, "b", 0, 0.9), L("b", 0, "c", 0, 0.85), L("c", 0, "a", 1, 0.7)])
    assert (NodeRef("a", 1),) in clusters
    assert all(len({r.fragment for r in cl}) == len(cl) for cl in clusters)


def test_clusters_do_not_depend_on_link_order():
    links = [L("a", 0, "b", 0, 0.9), L("b", 0, "c", 1, 0.9), L("a", 1, "c", 1, 0.9), L("c", 0, "a", 0, 0.5)]
    first = cluster_nodes({"a": 2, "b": 1, "c": 2}, links)
    assert first == cluster_nodes({"c": 2, "a": 2, "b": 1}, links[::-1])


def test_voxel_downsample_averages_per_voxel():
    pts = np.array([[0.001, 0, 0], [0.003, 0, 0], [0.5, 0.5, 0.5]], dtype=np.float32)
    cols = np.array([[0, 0, 0], [100, 100, 100], [255, 0, 0]], dtype=np.uint8)
    out, c = voxel_downsample(pts, cols, 0.02)
    np.testing.assert_allclose(out, [[0.002, 0, 0], [0.5, 0.5, 0.5]], atol=1e-6)
    assert c.tolist() == [[50, 50, 50], [255, 0, 0]]


def _crop_pair():
    """One table seen whole by robot a and cut in half by robot b (b's frame rotated and moved)."""
    T_b_from_a = yaw_transform(1.0, (2.0, -1.0, 0.0))
    table = Box(center=np.array([1.0, 1.0, 0.4]), size=np.array([2.0, 1.0, 0.8]))
    half = Box(center=np.array([1.5, 1.0, 0.4]), size=np.array([1.0, 1.0, 0.8]))
    pts = np.random.default_rng(0).uniform([0, 0.5, 0], [2, 1.5, 0.8], (400, 3)).astype(np.float32)
    a = Fragment(nodes=(Node("t", points=pts, box=table, caption="a wooden table", label="table"),
                        Node("c", box=Box(center=np.array([0.0, 3.0, 0.5]), size=np.array([0.5, 0.5, 1.0])),
                             label="chair", caption="a chair")),
                 edges=(Edge("c", "t", "next to"),), session="r1")
    keep = pts[:, 0] >= 1.0
    b_local = Fragment(nodes=(Node("x", points=pts[keep], box=half, caption="A wooden  table", label="desk",
                                   referrals=("the table by the wall",)),
                              Node("y", box=Box(center=np.array([3.0, 1.0, 0.2]), size=np.array([0.3, 0.3, 0.4])),
                                   label="box", caption="a box")),
                       edges=(Edge("y", "x", "next to"), Edge("y", "x", "left of")), session="r2")
    return a, transform_fragment(T_b_from_a, b_local), T_b_from_a


def test_fused_node_unions_the_crops_votes_the_label_and_dedups_captions():
    a, b, T_b_from_a = _crop_pair()
    poses = {"a": np.eye(4), "b": invert(T_b_from_a)}
    g = build_unified_graph({"a": a, "b": b}, poses, {"a": 0, "b": 0}, [L("a", 0, "b", 0, 0.93)])
    table = g.node_of("a", 0)
    assert table is g.node_of("b", 0) and len(table.members) == 2
    np.testing.assert_allclose(table.box.center, [1.0, 1.0, 0.4], atol=1e-6)  # whole again
    np.testing.assert_allclose(np.sort(table.box.size), [0.8, 1.0, 2.0], atol=1e-6)
    assert table.captions == ("a wooden table",)  # the same caption twice (case, spaces) is one
    assert table.referrals == ("the table by the wall",)
    assert table.label in {"desk", "table"}  # a tie of one vote each: alphabetical
    assert table.label == "desk"
    assert {m.similarity for m in table.members} == {0.93}
    # fused points in the map frame: b's half lands on a's, so voxels hardly grow
    assert len(table.points) <= len(voxel_downsample(a.nodes[0].points, None, 0.02)[0]) + 5
    # edges on clusters; relation names kept; the unmatched chair and box keep theirs
    rel = {(e.source, e.target): e.relations for e in g.edges}
    chair, box = g.node_of("a", 1).id, g.node_of("b", 1).id
    assert rel == {(chair, table.id): ("next to",), (box, table.id): ("left of", "next to")}
    assert len(g.nodes) == 3


def _scenario(seed: int = 0):
    scans = generate_scenes(2, seed)
    return cut_scenario(scans[0], 3, np.random.default_rng(seed))


def _signature(state: MapState) -> tuple:
    """The unified graph up to ids: clusters as sets of (fragment key, node id), edges on those."""
    g = state.unified_graph(fuse_geometry=False)
    key = {n.id: frozenset((state.fragment(m.fragment).key, m.node_id) for m in n.members) for n in g.nodes}
    return (frozenset(key.values()),
            frozenset((key[e.source], key[e.target], e.relations) for e in g.edges),
            frozenset((key[n.id], n.label, n.captions) for n in g.nodes))


def test_same_fragments_in_any_order_give_the_same_unified_graph():
    sc = _scenario()
    enc = BaselineEncoder()
    sigs = []
    for order in ([0, 1, 2], [2, 0, 1], [1, 2, 0]):
        state = MapState()
        for k in order:
            f = sc.fragments[k]
            state.add(f"up{len(state.fragments)}", f, enc.encode(f), order_key=f.key)
        sigs.append(_signature(state))
    assert sigs[0] == sigs[1] == sigs[2]
    assert any(len(c) > 1 for c in sigs[0][0])  # something was merged


def test_map_state_places_fragments_merges_true_partners_and_forgets_deleted_ones():
    sc = _scenario(seed=2)
    enc = BaselineEncoder()
    state = MapState()
    placements = [state.add(f"f{k}", f, enc.encode(f), order_key=f.key) for k, f in enumerate(sc.fragments)]
    assert placements[0].component == 0 and np.allclose(placements[0].pose, np.eye(4))
    assert placements[1].in_map_frame  # verified against the anchor as soon as it arrived
    poses = state.poses()
    assert poses.rejected == {("f0", "f2")}  # slabs 0 and 2 barely overlap: that link disagrees with the loop
    for k in range(3):
        truth = invert(sc.T_scan_from_fragment[0]) @ sc.T_scan_from_fragment[k]
        assert poses.in_map_frame(f"f{k}")
        assert np.linalg.norm(poses.poses[f"f{k}"][:3, 3] - truth[:3, 3]) < 0.05
    merged = [cl for cl in state.clusters() if len(cl) > 1]
    ids = [{state.fragment(r.fragment).nodes[r.index].id for r in cl} for cl in merged]
    assert sum(len(i) == 1 for i in ids) >= 0.8 * len(ids)  # mostly the same object
    state.remove(["f1"])
    assert "f1" not in state.fragments
    assert all(r.fragment != "f1" for cl in state.clusters() for r in cl)
    assert all("f1" not in (lk.source, lk.reference) for lk in state.links)


def test_adding_a_fragment_twice_is_refused():
    sc = _scenario()
    state = MapState()
    f = sc.fragments[0]
    state.add("a", f, BaselineEncoder().encode(f))
    with pytest.raises(ValueError, match="already"):
        state.add("a", f, BaselineEncoder().encode(f))


def test_geometric_association_recovers_the_pairs_embedding_matches_miss_on_real_layouts():
    """Real ScanNet layouts (validation scans), cut into 4 robots' fragments each: once fragments
    share a frame, associating nodes by box overlap + label finds far more of the true pairs than
    the verified embedding matches alone, and keeps precision."""
    from dataclasses import replace

    from shared_data import data_path
    from sgalign_client.io.scannet import load_scannet_layout
    from sgalign_server.evaluate_merge import pair_counts
    from sgalign_server.matching.global_map import MergeConfig
    from sgalign_server.matching.verify import AssociationConfig

    folder = data_path("scannet-layouts", "train")
    scans = [load_scannet_layout(folder / f"{s}.json") for s in ("scene0007_00", "scene0017_00", "scene0057_00")]
    enc = BaselineEncoder()
    # the verified matches alone: nothing passes the overlap gate, and they skip it
    off = MergeConfig(associate=AssociationConfig(min_overlap=2.0, max_distance=0.0, gate_preferred=False),
                      associate_posed_pairs=False)
    totals = {}
    for name, config in (("on", MergeConfig()), ("off", off)):
        pred = true = correct = 0
        for i, scan in enumerate(scans):
            sc = cut_scenario(scan, 4, np.random.default_rng(i))
            state, truth = MapState(config), {}
            for k, f in enumerate(sc.fragments):
                state.add(f"f{k}", f, enc.encode(f), order_key=f"{k}")
                truth.update({(f"f{k}", j): n.id for j, n in enumerate(f.nodes)})
            c = pair_counts(state, truth)
            pred, true, correct = pred + c.predicted, true + c.true, correct + c.correct
        totals[name] = (correct / pred, correct / true)
    (p_on, r_on), (p_off, r_off) = totals["on"], totals["off"]
    assert r_on >= r_off + 0.1, totals
    assert p_on >= 0.95, totals


def test_incremental_poses_candidates_and_clusters_equal_a_full_solve_after_every_upload():
    """The map re-solves only the components an upload touches and scores candidates against one
    stacked matrix: both must give exactly what solving / scoring everything from scratch gives."""
    from sgalign_server.matching.global_map import _Entry, node_geometry
    from sgalign_server.matching.metrics import alignment_score
    from sgalign_server.matching.poses import solve_poses

    scans = generate_scenes(3, 5)
    frags = [f for i, s in enumerate(scans) for f in cut_scenario(s, 3, np.random.default_rng(i)).fragments]
    order = np.random.default_rng(1).permutation(len(frags))
    enc = BaselineEncoder()
    state = MapState()
    for step, k in enumerate(order):
        f = frags[k]
        vec = enc.encode(f)
        entry_scores = sorted((-max(alignment_score(vec, state._entries[n].vectors),
                                    alignment_score(state._entries[n].vectors, vec)), state._entries[n].order_key, n)
                              for n in state.fragments)
        expected = [n for s, _, n in entry_scores if -s >= state.config.candidate_score][: state.config.max_candidates]
        probe = _Entry(f, np.asarray(vec, dtype=np.float32), node_geometry(f), f"k{k}")
        assert state._candidates(probe) == expected
        state.add(f"k{k}", f, vec, order_key=f"k{k}")
        if step == 5:
            state.remove([state.fragments[1]])
        inc = state.poses()
        full = solve_poses(state.fragments, state._pose_links(state._links.values()), state.config.poses)
        assert inc.components == full.components and inc.anchors == full.anchors
        assert inc.rejected == full.rejected and set(inc.optimised) == set(full.optimised)
        assert inc.links_used == full.links_used
        for name in state.fragments:
            np.testing.assert_array_equal(inc.poses[name], full.poses[name])
        # clusters solved per component and kept for untouched ones == one global clustering
        assert state.clusters() == cluster_nodes({n: len(state.fragment(n).nodes) for n in state.fragments},
                                                 state.node_links())
    assert len(state.links) >= 2  # the rooms were linked up: the comparison covered real components


def _corridor(n_windows: int, seed: int = 0) -> list[Fragment]:
    """Windows of 10 objects along one 0.6 m-spaced strip, each sharing 7 with the next, each in
    its own random frame: one component whose fragments meet only their neighbours."""
    rng = np.random.default_rng(seed)
    objects = []
    for i in range(3 * n_windows + 7):
        size = rng.uniform(0.2, 1.0, 3)
        centre = np.array([0.6 * i, rng.uniform(0, 3), size[2] / 2])
        pts = (centre + (rng.random((24, 3)) - 0.5) * size).astype(np.float32)
        objects.append(Node(id=f"o{i}", points=pts, box=Box(centre, size), label=("chair", "table", "lamp")[i % 3]))
    out = []
    for k in range(n_windows):
        part = tuple(objects[3 * k:3 * k + 10])
        edges = tuple(Edge(a.id, b.id, "next to") for a, b in zip(part, part[1:]))
        T = yaw_transform(float(rng.uniform(0, 2 * np.pi)), [*rng.uniform(-2, 2, 2), 0.0])
        out.append(transform_fragment(T, Fragment(nodes=part, edges=edges, map_id="m", session=f"r{k}")))
    return out


def test_the_pairs_that_cannot_meet_are_skipped_and_the_node_links_stay_the_same(monkeypatch):
    """node_links() associates every pair of one component whose extents meet; the bound of
    _may_meet leaves out most pairs of a long map and none that the exact test would keep."""
    enc = BaselineEncoder()
    state = MapState()
    for k, f in enumerate(_corridor(16)):
        state.add(f"f{k:02d}", f, enc.encode(f))
    placed = state.poses()
    assert len(set(placed.components.values())) == 1  # one component: every pair is looked at
    ordered = sorted(state.fragments, key=lambda n: (state._entries[n].order_key, n))
    near = list(state._may_meet(ordered, placed))
    assert near == sorted(near) and all(i < j for i, j in near)  # row by row, as the full loop
    meets = {(i, j) for i, a in enumerate(ordered) for j, b in enumerate(ordered)
             if i < j and state._extents_meet(a, b, np.linalg.solve(placed.poses[b], placed.poses[a]))}
    assert meets and meets <= set(near)  # never leaves out a pair that meets
    assert len(near) < 0.5 * len(ordered) * (len(ordered) - 1) / 2  # most pairs skipped
    links = state.node_links()
    state._assoc = {}
    every_pair = lambda self, names, placed: ((i, j) for i in range(len(names)) for j in range(i + 1, len(names)))  # noqa: E731
    monkeypatch.setattr(MapState, "_may_meet", every_pair)
    assert state.node_links() == links  # the same links in the same order as the full loop


def test_the_unified_graph_is_kept_until_the_map_changes():
    enc = BaselineEncoder()
    state = MapState()
    frags = _corridor(4)
    for k, f in enumerate(frags[:3]):
        state.add(f"f{k}", f, enc.encode(f))
    graph = state.unified_graph()
    assert state.unified_graph() is graph and state.unified_graph(fuse_geometry=False) is not graph
    state.add("f3", frags[3], enc.encode(frags[3]))
    grown = state.unified_graph()
    assert grown is not graph and len(grown.nodes) > len(graph.nodes)
    state.remove(["f3"])
    rebuilt = state.unified_graph()  # the graph of the same three fragments again
    assert rebuilt is not graph and rebuilt.edges == graph.edges
    assert [(n.id, n.members, n.label) for n in rebuilt.nodes] == [(n.id, n.members, n.label) for n in graph.nodes]
    for a, b in zip(rebuilt.nodes, graph.nodes):
        np.testing.assert_array_equal(a.points, b.points)


def test_reachable_recall_links_only_pairs_that_keep_a_common_box_face():
    from sgalign_server.data.scenarios import Scenario
    from sgalign_server.evaluate_merge import reachable_recall

    def node(i: str, size) -> Node:
        return Node(id=i, box=Box(center=np.zeros(3), size=np.asarray(size, dtype=np.float64)))

    full = [1.0, 0.5, 0.8]
    scan = Fragment(nodes=tuple(node(i, full) for i in "abcdef"))
    cut = [0.6, 0.5, 0.8]  # cut by a slab edge: no longer the scan's box
    f0 = Fragment(nodes=(node("a", full), node("b", cut), node("c", cut)))
    f1 = Fragment(nodes=(node("a", cut), node("b", cut), node("c", cut), node("d", cut), node("e", cut)))
    f2 = Fragment(nodes=(node("c", cut), node("d", cut), node("e", cut), node("f", full)))
    eye = (np.eye(4),) * 3
    sc = Scenario("s", (f0, f1, f2), eye)
    r = reachable_recall([sc], [scan])
    # true pairs: f0-f1 share a, b, c (3); f1-f2 share c, d, e (3); f0-f2 share c (1): 7 in all
    assert r["shared"] == 1.0  # both 3-object pairs linked: all three fragments joined
    # f0-f1 keep a's face (a is uncut in f0); f1-f2 share only objects cut in both: f2 stays alone
    assert r["face_kept"] == 3 / 7
    assert r["uncut_in_both"] == 0.0
    assert reachable_recall([sc], [scan], min_shared=4)["shared"] == 0.0


def test_merge_pair_audit_counts_every_pair_of_the_scenarios_once(tmp_path):
    import importlib.util
    import json

    from shared_data import REPO

    spec = importlib.util.spec_from_file_location("merge_pair_audit", REPO / "scripts" / "merge_pair_audit.py")
    audit = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(audit)
    out = tmp_path / "audit.json"
    assert audit.main(["--dataset", "synthetic", "--scenarios", "2", "--model", "baseline", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    from sgalign_server.evaluate import EvalOptions
    from sgalign_server.evaluate_merge import _scans, make_scenarios
    from sgalign_client.modalities import parse_modalities

    scen = make_scenarios(_scans("synthetic", EvalOptions(dataset="synthetic", n_pairs=2, seed=0)), 2, 0,
                          parse_modalities("PMSTR"), "synthetic")
    sharing = sum(1 for sc in scen for i, a in enumerate(sc.fragments) for b in sc.fragments[i + 1:]
                  if {n.id for n in a.nodes} & {n.id for n in b.nodes})
    rows = report["pairs"]
    assert sum(r["right"] + r["wrong"] + r["none"] for r in rows) == sharing
    assert all(r["accepted_right"] <= r["right"] and r["accepted_wrong"] <= r["wrong"] for r in rows)
    assert sum(report["cross_place_pairs"].values()) > 0


def test_candidate_matrix_grows_in_place_and_is_rebuilt_after_a_removal():
    """MapState's stacked matrix of normalised node embeddings (candidate scoring) grows into
    doubling buffers as fragments arrive and starts again after a removal: at every step it is the
    stack of the stored fragments' normalised rows and their best self-similarities."""
    from types import SimpleNamespace

    from sgalign_server.matching.similarity import l2_normalise

    rng = np.random.default_rng(4)
    state = MapState()
    stored = []
    for i in range(40):  # 40 x 5-40 rows: past the first buffer (256 rows) and one doubling
        vectors = rng.normal(size=(int(rng.integers(5, 40)), 8)).astype(np.float32)
        stored.append((f"f{i:02d}", SimpleNamespace(vectors=vectors, unit=l2_normalise(vectors))))
        if i == 25:
            del stored[3]
            state._norm = None  # what MapState.remove does
        if i == 33:
            del stored[0]  # not told: the cached names are no longer a prefix of the stored ones
        A, best, offsets = state._stored_matrix(stored)
        want = np.concatenate([l2_normalise(e.vectors) for _, e in stored])
        np.testing.assert_array_equal(A, want)
        for (_, e), lo, hi in zip(stored, offsets[:-1], offsets[1:]):
            y = l2_normalise(e.vectors)
            yy = y @ y.T
            np.fill_diagonal(yy, -np.inf)
            np.testing.assert_array_equal(best[lo:hi], yy.max(axis=1))
    assert len(state._norm[0]) > 256 and offsets[-1] == len(A)
