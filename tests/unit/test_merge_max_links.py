"""An upload stops verifying once it has ``MergeConfig.max_links`` links, or once a link shows it
revisits a place of the map (``MergeConfig.revisit_share``); the map's poses answer for the
candidates it left (``Placement.posed``), checked by ``verify_posed``."""

from __future__ import annotations

import dataclasses

import numpy as np

from sgalign_client.geometry import invert, transform_fragment, yaw_transform
from sgalign_server.data.synthetic import generate_scenes
from sgalign_server.matching.baseline import BaselineEncoder
from sgalign_server.matching.global_map import MapState, MergeConfig
from sgalign_server.matching.similarity import cosine_similarity
from sgalign_server.matching.verify import VerifyConfig, verify_pair, verify_posed


def _copies(n: int = 5):
    """One generated room seen whole ``n`` times, each in its own frame: (fragments, T_copy_from_room)."""
    room = generate_scenes(1, 3)[0]
    rng = np.random.default_rng(0)
    Ts = [yaw_transform(float(rng.uniform(-np.pi, np.pi)), [*rng.uniform(-4, 4, 2), 0.0]) for _ in range(n)]
    return [transform_fragment(T, room).replace(key=f"copy{i}") for i, T in enumerate(Ts)], Ts


def test_an_upload_stops_verifying_at_max_links_and_the_map_poses_the_rest():
    frags, Ts = _copies(5)
    enc = BaselineEncoder()
    vecs = [enc.encode(f) for f in frags]
    state = MapState(MergeConfig(max_links=2, revisit_share=None))
    every = MapState(MergeConfig(max_links=None, revisit_share=None))
    for i, (f, v) in enumerate(zip(frags, vecs)):
        p = state.add(f"c{i}", f, v, order_key=f.key, ranked=3)
        q = every.add(f"c{i}", f, v, order_key=f.key)
        assert len(q.checked) == min(i, 4) and len(q.links) == min(i, 4)  # every copy overlaps every other
        assert len(p.links) == min(i, 2) and len(p.checked) == min(i, 2)  # none refused: it stopped at two
        # the candidates it did not verify are the ones `every` verified after those two, each with
        # the transform the map's poses give, which is the truth (all copies are of one room)
        assert set(p.posed) == {lk.reference if lk.source == f"c{i}" else lk.source for lk in q.links[2:]}
        for other, T in p.posed.items():
            truth = Ts[int(other[1:])] @ invert(Ts[i])
            np.testing.assert_allclose(T, truth, atol=1e-4)
        # the best-scoring stored copies for the summary: the verified ones first, then the posed
        names = [n for n, _ in p.ranked]
        assert len(names) == min(i, 3) and all(sc == 1.0 for _, sc in p.ranked)
        verified = [lk.reference if lk.source == f"c{i}" else lk.source for lk in p.checked]
        assert set(names[: len(verified)]) == set(verified[:3]) and set(names[len(verified):]) <= set(p.posed)
    assert len(state.links) == 1 + 2 + 2 + 2 < len(every.links)
    # fewer links, the same map: every fragment in one frame, the same clusters
    assert all(state.poses().in_map_frame(f"c{i}") for i in range(5))
    assert state.clusters() == every.clusters()
    # a replayed upload asks for its links and posed candidates as the map stands now: two each
    linked = {lk.reference if lk.source == "c4" else lk.source for lk in state.links_of("c4")}
    again, ranked = state.posed_and_ranked("c4", ranked=3)
    assert len(linked) == 2 and set(again) == {"c0", "c1", "c2", "c3"} - linked
    # ... and its best-scoring others: copies all score 1, so the linked ones come first, then a posed one
    assert [sc for _, sc in ranked] == [1.0, 1.0, 1.0] and {n for n, _ in ranked[:2]} == linked
    assert ranked[2][0] in again
    for other, T in again.items():
        np.testing.assert_allclose(T, Ts[int(other[1:])] @ invert(Ts[4]), atol=1e-4)


def test_a_revisit_verifies_one_pair_and_the_map_poses_the_rest_of_its_place():
    """Whole copies of one room: the first link verifies every node, so an upload verifies no other
    copy (all in that link's component); the map is the one that verifying every pair builds."""
    frags, Ts = _copies(5)
    enc = BaselineEncoder()
    vecs = [enc.encode(f) for f in frags]
    state = MapState(MergeConfig())
    every = MapState(MergeConfig(max_links=None, revisit_share=None))
    for i, (f, v) in enumerate(zip(frags, vecs)):
        p = state.add(f"c{i}", f, v, order_key=f.key, ranked=3)
        every.add(f"c{i}", f, v, order_key=f.key)
        assert len(p.checked) == len(p.links) == min(i, 1)
        if i:
            assert len(p.links[0].verification.verified) == len(f.nodes)  # a revisit: every node verified
        linked = {lk.reference if lk.source == f"c{i}" else lk.source for lk in p.links}
        assert set(p.posed) == {f"c{k}" for k in range(i)} - linked  # the rest of its place, posed
        for other, T in p.posed.items():
            np.testing.assert_allclose(T, Ts[int(other[1:])] @ invert(Ts[i]), atol=1e-4)
    assert len(state.links) == 4
    assert all(state.poses().in_map_frame(f"c{i}") for i in range(5))
    assert state.clusters() == every.clusters()


def test_partial_overlaps_are_no_revisit():
    """Slabs of one scan, each overlapping its neighbours in part (the merge scenarios' cut): no
    link covers most of a fragment, so the revisit rule changes no verification and no link."""
    from sgalign_server.data.scenarios import cut_scenario

    enc = BaselineEncoder()
    slabs = list(cut_scenario(generate_scenes(1, 7)[0], 5, np.random.default_rng(3)).fragments)
    states = [MapState(MergeConfig()), MapState(MergeConfig(revisit_share=None))]
    for k, f in enumerate(slabs):
        v = enc.encode(f)
        a, b = (st.add(f"s{k}", f, v, order_key=f.key) for st in states)
        assert [(lk.source, lk.reference) for lk in a.checked] == [(lk.source, lk.reference) for lk in b.checked]
    assert sorted(states[0]._links) == sorted(states[1]._links) and len(states[0].links) >= 2
    assert len(a.checked) == 3  # the last slab verified its three candidates, links or not


def test_verify_posed_verifies_a_right_transform_and_refuses_a_wrong_one():
    frags, Ts = _copies(2)
    a, b = frags
    enc = BaselineEncoder()
    va, vb = enc.encode(a), enc.encode(b)
    sim = cosine_similarity(va, vb)
    cfg = VerifyConfig()
    truth = Ts[1] @ invert(Ts[0])
    registered = verify_pair(a, b, sim, cfg, src_embeddings=va, ref_embeddings=vb)
    posed = verify_posed(a, b, sim, truth, cfg, src_embeddings=va, ref_embeddings=vb)
    assert registered.overlaps and posed.overlaps
    assert [(m.source, m.reference) for m in posed.verified] == [(m.source, m.reference) for m in registered.verified]
    assert posed.evidence == registered.evidence and posed.alignment_score == registered.alignment_score
    np.testing.assert_array_equal(posed.registration.T, truth)
    assert len(posed.registration.inliers) == len(posed.verified) and posed.registration.rmse < 1e-3
    assert 0.9 < posed.registration.confidence <= 1.0 and posed.candidates == ()
    # two metres off: nothing lands on its partner, no registration, no overlap
    wrong = yaw_transform(0.0, (2.0, 0.0, 0.0)) @ truth
    off = verify_posed(a, b, sim, wrong, cfg)
    assert off.registration is None and not off.overlaps and np.isnan(off.alignment_score)
    # the verdict is the hand-set rules': more evidence required than there is -> refused
    strict = dataclasses.replace(cfg, min_evidence=posed.evidence + 1.0)
    assert not verify_posed(a, b, sim, truth, strict).overlaps


def test_any_upload_order_gives_the_same_unified_graph_with_more_partners_than_links():
    """Copies of one room, and one scan cut into five slabs that reach past their neighbours:
    every fragment has three or four partners, more than the two links an upload makes, and the
    order of the uploads still does not change the unified graph (the pairs left unlinked are
    associated under the poses)."""
    from sgalign_server.data.scenarios import cut_scenario

    from test_merge import _signature

    enc = BaselineEncoder()
    copies, _ = _copies(5)
    slabs = list(cut_scenario(generate_scenes(1, 7)[0], 5, np.random.default_rng(3), overlap=1.2).fragments)
    for frags in (copies, slabs):
        vecs = [enc.encode(f) for f in frags]
        sigs, links = [], []
        for order in ([0, 1, 2, 3, 4], [4, 3, 2, 1, 0], [2, 0, 4, 1, 3], [1, 3, 0, 4, 2]):
            state = MapState(MergeConfig(max_links=2))
            for k in order:
                state.add(f"u{k}", frags[k], vecs[k], order_key=frags[k].key)
            sigs.append(_signature(state))
            links.append(len(state.links))
        assert all(s == sigs[0] for s in sigs)
        assert max(links) <= 1 + 2 * 3 and any(len(c) > 2 for c in sigs[0][0])  # capped, and merged


def test_a_fragment_with_one_link_into_a_tree_is_posed_as_the_whole_solve_would_pose_it():
    """The map keeps its poses when an upload adds a leaf to an unoptimised component (one link) or
    a component of its own (none); after every upload they equal, bit for bit, solve_poses over
    all the map's fragments and links: with the new fragment on either side of its link (order
    keys rising or falling), and where loops make it optimise (two links per upload), also for a
    fragment then added with one link into that optimised component."""
    from sgalign_server.matching.global_map import PairLink
    from sgalign_server.matching.poses import solve_poses

    def assert_solved(state: MapState) -> None:
        got = state.poses()
        want = solve_poses(state.fragments, state._pose_links(state._links.values()), state.config.poses)
        assert (got.components, got.anchors, got.links_used) == (want.components, want.anchors, want.links_used)
        assert (got.optimised, got.rejected) == (want.optimised, want.rejected)
        for name in state.fragments:
            np.testing.assert_array_equal(got.poses[name], want.poses[name])

    frags, _ = _copies(4)
    other = generate_scenes(1, 11)[0].replace(key="elsewhere")
    enc = BaselineEncoder()
    order = [frags[0], other, *frags[1:]]
    vecs = [enc.encode(f) for f in order]
    for config in (MergeConfig(), MergeConfig(max_links=2, revisit_share=None)):
        for key in (lambda i: f"a{i}", lambda i: f"z{9 - i}"):  # the new fragment: the link's reference, its source
            state = MapState(config)
            for i, (f, v) in enumerate(zip(order, vecs)):
                state.add(f"f{i}", f, v, order_key=key(i))
                assert_solved(state)
            placed = state.poses()
            assert placed.components["f1"] == 1 and len(placed.anchors) == 2  # the other room alone
            assert bool(placed.optimised) == (config.revisit_share is None)  # loops without the revisit rule
            lk = state.links[0]  # a copy of its reference, added with that one link
            state.add_known("dup", state.fragment(lk.reference), vecs[int(lk.reference[1:])],
                            [PairLink(lk.source, "dup", lk.verification)], order_key="m")
            assert_solved(state)
