"""Box-aware registration and pair verification: cropped boxes, look-alikes, non-overlapping rooms."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sgalign_client.fragment import Box, Fragment, Node
from sgalign_client.geometry import invert, rotation_error_deg, transform_fragment, yaw_transform
from sgalign_server.data.protocol import make_negative_pair, make_subscan_pair
from sgalign_server.data.synthetic import generate_scenes
from sgalign_server.matching.baseline import BaselineEncoder
from sgalign_server.matching.box_registration import face_residuals, node_geometry, register_boxes
from sgalign_server.matching.registration import Registration, RegistrationConfig
from sgalign_server.matching.similarity import Match, cosine_similarity
from sgalign_server.matching.verify import VerifyConfig, dual_softmax, verify_pair


def room(n: int = 12, seed: int = 0) -> list[Box]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        size = rng.uniform(0.3, 1.5, 3)
        out.append(Box(center=np.array([*rng.uniform(-4, 4, 2), size[2] / 2]), size=size, yaw=float(rng.uniform(0, 3))))
    return out


def cut(box: Box, share: float) -> Box:
    """The box cut along its own x: only the high ``share`` of it is seen."""
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    shift = (1 - share) * box.size[0] / 2
    return Box(center=box.center + np.array([c * shift, s * shift, 0.0]),
               size=np.array([share * box.size[0], box.size[1], box.size[2]]), yaw=box.yaw)


def frag(boxes: list[Box]) -> Fragment:
    return Fragment(nodes=tuple(Node(f"o{i}", box=b) for i, b in enumerate(boxes)))


def test_face_residual_is_zero_for_a_cropped_box_under_the_true_transform_only():
    boxes = room(4)
    src = frag(boxes)
    T = yaw_transform(0.7, (1.0, -2.0, 0.0))
    ref = transform_fragment(T, frag([cut(b, 0.5) for b in boxes]))
    g_src, g_ref = node_geometry(src), node_geometry(ref)
    matches = np.array([[i, i] for i in range(4)])
    res, _, _ = face_residuals(T[None, :3, :3], T[None, :3, 3], g_src, g_ref, matches)
    np.testing.assert_allclose(res[0], 0.0, atol=1e-9)  # the kept faces agree although the centres do not
    centre_gap = np.linalg.norm(g_src.centres @ T[:3, :3].T + T[:3, 3] - g_ref.centres, axis=1)
    assert (centre_gap > 0.1).all()
    T_off = yaw_transform(0.7, (1.3, -2.0, 0.0))
    res_off, _, _ = face_residuals(T_off[None, :3, :3], T_off[None, :3, 3], g_src, g_ref, matches, long_slack=False)
    assert (res_off[0] > 0.1).all()


def test_long_boxes_cut_on_both_ends_are_loose_along_their_length_only():
    """Two robots see one 4 m wall through windows of one width: same size, 1 m apart along it.
    Under the true transform that wall is within its slack (and weighs little); a small box is exact."""
    T = yaw_transform(0.4, (1.0, 2.0, 0.0))
    wall_a = Box(center=np.array([0.0, 0.0, 1.0]), size=np.array([2.0, 0.1, 2.0]))
    wall_b = Box(center=np.array([1.0, 0.0, 1.0]), size=np.array([2.0, 0.1, 2.0]))  # the next window along x
    cup = Box(center=np.array([0.5, 1.0, 0.8]), size=np.array([0.1, 0.1, 0.15]))
    src, ref = node_geometry(frag([wall_a, cup])), node_geometry(transform_fragment(T, frag([wall_b, cup])))
    m = np.array([[0, 0], [1, 1]])
    res, _, cert = face_residuals(T[None, :3, :3], T[None, :3, 3], src, ref, m)
    exact, _, cert_exact = face_residuals(T[None, :3, :3], T[None, :3, 3], src, ref, m, long_slack=False)
    assert exact[0, 0] > 0.15 and res[0, 0] < 0.2  # the wall: 1 m off, slack 0.6 * (2.0 - 0.5) = 0.9
    assert res[0, 1] == exact[0, 1] == 0.0 and cert[0, 1] == 1.0  # the small cup is untouched
    # a loose agreement proves less: the wall's long axis votes at exp(-0.9 / 0.4), its thin axis fully
    assert cert[0, 0] == pytest.approx(0.5 * (1.0 + np.exp(-0.9 / 0.4))) and cert[0, 0] < cert_exact[0, 0] == 1.0
    across = yaw_transform(0.4, (1.0, 2.0, 0.0)) @ yaw_transform(0.0, (0.0, 0.5, 0.0))  # 0.5 m across the wall
    res_x, _, _ = face_residuals(across[None, :3, :3], across[None, :3, 3], src, ref, m)
    assert res_x[0, 0] > 0.4  # no slack across a wall's thickness


def test_register_boxes_recovers_the_transform_with_crops_and_wrong_candidates():
    boxes = room(12, seed=3)
    T = yaw_transform(2.2, (0.5, 1.5, 0.0))
    ref_boxes = [cut(b, 0.6) if i % 2 else b for i, b in enumerate(boxes)]  # half the objects cut
    src, ref = node_geometry(frag(boxes)), node_geometry(transform_fragment(T, frag(ref_boxes)))
    rng = np.random.default_rng(0)
    matches = [[i, i] for i in range(12)] + [[i, int(rng.integers(12))] for i in range(12)]  # + 12 wrong ones
    reg = register_boxes(src, ref, matches, np.ones(len(matches)), RegistrationConfig(icp=False))
    assert reg is not None
    assert rotation_error_deg(reg.T[:3, :3], T[:3, :3]) < 0.5
    assert np.linalg.norm(reg.T[:3, 3] - T[:3, 3]) < 0.02
    assert set(reg.inliers.tolist()) >= set(range(12)) - {i for i in range(12) if matches[12 + i][1] == i}


def test_dual_softmax_shares_the_weight_of_look_alikes():
    sim = np.array([[0.9, 0.89, 0.1], [0.9, 0.89, 0.1], [0.1, 0.1, 0.95]])
    w = dual_softmax(sim, 0.05)
    assert w[2, 2] > 0.9
    assert w[0, 0] < 0.5 and w[1, 1] < 0.5


def test_verify_pair_registers_sub_scans_and_refuses_different_rooms():
    scans = generate_scenes(6, 0)
    enc = BaselineEncoder()
    rng = np.random.default_rng(0)
    hits = 0
    tried = 0
    for scan in scans[:4]:
        pair = make_subscan_pair(scan, rng)
        if pair is None:
            continue
        tried += 1
        es, er = enc.encode(pair.source), enc.encode(pair.reference)
        v = verify_pair(pair.source, pair.reference, cosine_similarity(es, er), src_embeddings=es, ref_embeddings=er)
        if v.overlaps:
            err = np.linalg.norm(np.asarray(v.registration.T)[:3, 3] - pair.T_ref_from_src[:3, 3])
            hits += int(err < 0.2)
    assert tried >= 3 and hits >= tried - 1
    refused = 0
    for a, b in [(0, 3), (1, 4), (2, 5)]:
        neg = make_negative_pair(scans[a], scans[b], rng)
        es, er = enc.encode(neg.source), enc.encode(neg.reference)
        v = verify_pair(neg.source, neg.reference, cosine_similarity(es, er), src_embeddings=es, ref_embeddings=er)
        refused += int(not v.overlaps)
    assert refused == 3


def test_below_the_score_gate_the_registration_is_skipped_unless_asked_for_and_the_verdict_stays_no():
    """A pair whose alignment score misses the gate: by default no registration is made (the
    verdict is no whatever it finds); ``skip_registration_below_score=False`` makes it and reports
    the transform (what AlignFragments and evaluate's registration need), the verdict still no."""
    scan = generate_scenes(1, 0)[0]
    pair = make_subscan_pair(scan, np.random.default_rng(0))
    enc = BaselineEncoder()
    es, er = enc.encode(pair.source), enc.encode(pair.reference)
    sim = cosine_similarity(es, er)
    passing = verify_pair(pair.source, pair.reference, sim, src_embeddings=es, ref_embeddings=er)
    assert passing.overlaps and passing.registration is not None
    gate = VerifyConfig(min_alignment_score=passing.alignment_score + 0.01)
    skipped = verify_pair(pair.source, pair.reference, sim, gate, src_embeddings=es, ref_embeddings=er)
    assert skipped.registration is None and not skipped.overlaps and not skipped.verified
    asked_for = dataclasses.replace(gate, skip_registration_below_score=False)
    asked = verify_pair(pair.source, pair.reference, sim, asked_for, src_embeddings=es, ref_embeddings=er)
    assert not asked.overlaps and asked.alignment_score == passing.alignment_score
    np.testing.assert_array_equal(asked.registration.T, passing.registration.T)
    assert asked.verified == passing.verified and asked.evidence == passing.evidence
    assert np.linalg.norm(np.asarray(asked.registration.T)[:3, 3] - pair.T_ref_from_src[:3, 3]) < 0.2


def test_geometric_assignment_pairs_overlapping_crops_and_leaves_look_alikes_apart():
    """After registration: a table cut in half (lower similarity) is found by its overlap, of two
    look-alike chairs the one on top is taken, and a lamp overlapping a shelf is not merged into it."""
    from sgalign_server.matching.verify import AssociationConfig, geometric_assignment

    T = yaw_transform(1.2, (0.5, -1.0, 0.0))
    table = Box(center=np.array([0.0, 0.0, 0.4]), size=np.array([2.0, 1.0, 0.8]))
    chair1 = Box(center=np.array([2.0, 0.0, 0.5]), size=np.array([0.5, 0.5, 1.0]))
    chair2 = Box(center=np.array([2.0, 1.5, 0.5]), size=np.array([0.5, 0.5, 1.0]))
    shelf = Box(center=np.array([-2.0, 0.0, 1.0]), size=np.array([0.6, 0.6, 2.0]))
    lamp = Box(center=np.array([-2.0, 0.0, 1.0]), size=np.array([0.3, 0.3, 0.5]))
    src = Fragment(nodes=(Node("t", box=table, label="table"), Node("c1", box=chair1, label="chair"),
                          Node("c2", box=chair2, label="chair"), Node("s", box=shelf, label="shelf")))
    ref_local = Fragment(nodes=(Node("c", box=chair1, label="chair"), Node("t", box=cut(table, 0.5), label="table"),
                                Node("l", box=lamp, label="lamp")))
    ref = transform_fragment(T, ref_local)
    sim = np.array([[0.2, 0.75, 0.1],  # the half table looks less like the whole one than the chairs
                    [0.9, 0.1, 0.1],
                    [0.95, 0.1, 0.1],  # the other chair looks even more alike
                    [0.1, 0.1, 0.7]])  # shelf vs lamp: alike-ish, labels differ
    got = geometric_assignment(T, node_geometry(src), node_geometry(ref), sim, [n.label for n in src.nodes],
                               [n.label for n in ref.nodes])
    assert [(m.source, m.reference) for m in got] == [(0, 1), (1, 0)]
    # a similarity floor: below it even a perfect overlap is refused
    strict = geometric_assignment(T, node_geometry(src), node_geometry(ref), sim, [n.label for n in src.nodes],
                                  [n.label for n in ref.nodes], AssociationConfig(min_similarity=0.8))
    assert [(m.source, m.reference) for m in strict] == [(1, 0)]
    # under a wrong transform nothing overlaps: nothing is associated
    wrong = yaw_transform(1.2, (3.5, -1.0, 0.0))
    assert geometric_assignment(wrong, node_geometry(src), node_geometry(ref), sim, [n.label for n in src.nodes],
                                [n.label for n in ref.nodes]) == []


def test_a_verified_match_of_walls_meeting_at_a_corner_does_not_beat_the_overlapping_crop():
    """Two walls meet at a corner: the registration verifies wall a of the source against wall b of
    the reference (their faces agree at the corner), but their boxes hardly overlap; the crop of
    wall a in the reference overlaps it. The association gives a its crop, not the verified wall."""
    from dataclasses import replace

    from sgalign_server.matching.verify import AssociationConfig, geometric_assignment

    T = yaw_transform(0.7, (1.0, 2.0, 0.0))
    wall_a = Box(center=np.array([0.0, 2.0, 1.2]), size=np.array([0.1, 4.0, 2.4]))  # along y, x = 0
    wall_b = Box(center=np.array([2.0, 0.0, 1.2]), size=np.array([4.0, 0.1, 2.4]))  # along x: the corner at the origin
    crop_a = Box(center=np.array([0.0, 1.0, 1.2]), size=np.array([0.1, 2.0, 2.4]))  # the near half of wall a
    src = Fragment(nodes=(Node("a", box=wall_a, label="wall"),))
    ref = transform_fragment(T, Fragment(nodes=(Node("b", box=wall_b, label="wall"), Node("a", box=crop_a, label="wall"))))
    sim = np.array([[0.9, 0.8]])
    verified = [Match(0, 0, 0.9)]
    geo_s, geo_r, labels = node_geometry(src), node_geometry(ref), (["wall"], ["wall", "wall"])
    got = geometric_assignment(T, geo_s, geo_r, sim, *labels, preferred=verified)
    assert [(m.source, m.reference) for m in got] == [(0, 1)]
    # without the gate (as before) the verified corner match took the wall
    old = geometric_assignment(T, geo_s, geo_r, sim, *labels, replace(AssociationConfig(), gate_preferred=False),
                               preferred=verified)
    assert [(m.source, m.reference) for m in old] == [(0, 0)]
    # without a box (and too few points for one) the registration verified the centres: two views
    # of one object whose centres lie 0.35 m apart (beyond max_distance) stay linked when verified,
    # and only then
    from sgalign_server.matching.box_registration import POINTS_BOX_MIN

    pts = np.random.default_rng(0).uniform(-0.5, 0.5, (POINTS_BOX_MIN - 1, 3)).astype(np.float32)
    src_p = Fragment(nodes=(Node("a", points=pts),))
    ref_p = transform_fragment(T, Fragment(nodes=(Node("a", points=pts + np.float32([0.35, 0.0, 0.0])),)))
    geo_ps, geo_pr = node_geometry(src_p), node_geometry(ref_p)
    assert not geo_ps.has_box.any()
    one = np.array([[0.9]])
    assert geometric_assignment(T, geo_ps, geo_pr, one, [None], [None]) == []
    assert [(m.source, m.reference) for m in geometric_assignment(T, geo_ps, geo_pr, one, [None], [None],
                                                                   preferred=[Match(0, 0, 0.9)])] == [(0, 0)]
    # a verified match whose boxes overlap keeps its preference over a more alike overlapping one
    far_a = Box(center=np.array([0.0, 3.0, 1.2]), size=np.array([0.1, 2.0, 2.4]))  # the far half of wall a
    ref3 = transform_fragment(T, Fragment(nodes=(Node("b", box=wall_b), Node("a", box=crop_a), Node("a2", box=far_a))))
    sim3, labels3 = np.array([[0.9, 0.8, 0.95]]), (["wall"], ["wall"] * 3)
    assert [(m.source, m.reference) for m in geometric_assignment(T, geo_s, node_geometry(ref3), sim3, *labels3)] \
        == [(0, 2)]
    assert [(m.source, m.reference) for m in geometric_assignment(
        T, geo_s, node_geometry(ref3), sim3, *labels3, preferred=[Match(0, 1, 0.8)])] == [(0, 1)]


def test_points_box_is_the_least_area_footprint_and_moves_with_the_fragment():
    """A node without a box gets the box of its points: for the points of a rotated table it is the
    table's box (yaw up to a quarter turn), whatever frame the points are given in; a crop of the
    points keeps the table's far face; collinear points have no box."""
    from sgalign_server.matching.box_registration import points_box

    rng = np.random.default_rng(3)
    local = rng.uniform([-1.0, -0.4, 0.0], [1.0, 0.4, 0.75], (400, 3))
    local[:8, :2] = [[-1, -0.4], [1, -0.4], [1, 0.4], [-1, 0.4], [-1, 0], [1, 0], [0, -0.4], [0, 0.4]]  # its corners and sides
    T = yaw_transform(0.6, (2.0, -1.0, 0.3))
    pts = local @ T[:3, :3].T + T[:3, 3]
    centre, half, yaw = points_box(pts)
    np.testing.assert_allclose(centre, [2.0, -1.0, 0.3 + local[:, 2].min() / 2 + local[:, 2].max() / 2], atol=1e-9)
    np.testing.assert_allclose(sorted(half[:2]), [0.4, 1.0], atol=1e-9)
    assert abs((yaw - 0.6 + np.pi / 4) % (np.pi / 2) - np.pi / 4) < 1e-9  # 0.6 up to a quarter turn
    T2 = yaw_transform(2.0, (-3.0, 5.0, 0.0))  # the same points in another robot's frame
    centre2, half2, yaw2 = points_box(pts @ T2[:3, :3].T + T2[:3, 3])
    np.testing.assert_allclose(centre2, T2[:3, :3] @ centre + T2[:3, 3], atol=1e-9)
    np.testing.assert_allclose(sorted(half2), sorted(half), atol=1e-9)
    # the crop (local x > 0.2) keeps the far end: its box's high face along the table is the table's
    kept = local[:, 0] > 0.2
    crop = np.concatenate([local[kept], [[0.2, -0.4, 0.0], [0.2, 0.4, 0.0]]])
    c3, h3, _ = points_box(crop)
    np.testing.assert_allclose([c3[0] + max(h3[:2]), min(h3[:2])], [1.0, 0.4], atol=1e-9)
    assert points_box(np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [2.0, 2.0, 1.0]] * 5)) is None


def test_point_clouds_without_boxes_register_by_their_points_boxes():
    """Two robots' fragments of one generated room whose objects carry only their partial point
    clouds (no box): the registration matches the points' boxes by faces and finds the true
    transform. (By centroids it could not: partial views of a wall or a bed have centroids metres
    apart.)"""
    from sgalign_client.geometry import invert
    from sgalign_server.evaluate_merge import make_scenarios
    from sgalign_server.matching.box_registration import node_geometry
    from sgalign_server.matching.metrics import registration_error

    sc = make_scenarios(generate_scenes(4, 0), 1, 0, frozenset("P"), "synthetic")[0]
    src, ref = sc.fragments[0], sc.fragments[1]
    geo = node_geometry(src)
    assert not any(n.box is not None for n in src.nodes + ref.nodes) and geo.has_box.all()
    # candidates as a good matcher gives them: the same object alike, the others less so
    sim = np.array([[0.9 if a.id == b.id else 0.3 for b in ref.nodes] for a in src.nodes])
    v = verify_pair(src, ref, sim)
    assert v.registration is not None and len(v.verified) >= 3
    shared = [i for i, a in enumerate(src.nodes) if any(a.id == b.id for b in ref.nodes)]
    truth = invert(sc.T_scan_from_fragment[1]) @ sc.T_scan_from_fragment[0]
    err = registration_error(np.asarray(v.registration.T), truth, geo.centres[shared])
    assert err.rmse < 0.2, err


def test_best_hypothesis_is_the_argmax_of_scoring_every_hypothesis_and_bounds_hold():
    """The branch and bound (score bounds, sparse exact scores, identical hypotheses scored once)
    picks the hypothesis that scoring all of them densely picks, on sub-scan pairs of generated
    rooms with their wrong candidates, every hypothesis listed twice."""
    from sgalign_server.matching import box_registration as B
    from sgalign_server.matching.registration import _yaw_hypotheses
    from sgalign_server.matching.similarity import top_k_matches

    enc = BaselineEncoder()
    rng = np.random.default_rng(1)
    checked = 0
    for scan in generate_scenes(6, 2):
        pair = make_subscan_pair(scan, rng)
        if pair is None:
            continue
        src, ref = node_geometry(pair.source), node_geometry(pair.reference)
        sim = cosine_similarity(enc.encode(pair.source), enc.encode(pair.reference))
        mt = np.array([[m.source, m.reference] for m in top_k_matches(sim, 3)
                       if src.placed[m.source] and ref.placed[m.reference]])
        w = np.maximum(sim[mt[:, 0], mt[:, 1]].astype(np.float64), 1e-3)
        R, t = _yaw_hypotheses(src.centres[mt[:, 0]], ref.centres[mt[:, 1]], B._pair_sets(mt, rng), 0.2)
        R, t = np.concatenate([R, R]), np.concatenate([t, t])  # every hypothesis twice
        res, _, cert = face_residuals(R, t, src, ref, mt)
        dense = B._score(res, cert, mt, w, 0.2)
        terms = B._MatchTerms(src, ref, mt)
        bound, near = B._score_bounds(R, t, terms, mt, w, 0.2, B._node_groups(mt))
        assert (bound * (1 + 1e-4) + 1e-6 >= dense).all()  # an upper bound of every score
        assert near[res < 0.2].all()  # and every entry that can gain is left to the exact score
        best = B._best_hypothesis(R, t, src, ref, mt, w, 0.2)
        assert best == int(np.argmax(dense)) and best < len(R) // 2  # the first of two equal ones
        checked += 1
    assert checked >= 4


def test_box_hypotheses_put_the_shared_face_of_two_crops_on_each_other():
    """Two crops of one wall that keep the same (high) end: their centres differ, a face
    hypothesis is the true transform."""
    from sgalign_server.matching.box_registration import _box_yaw_hypotheses

    wall = Box(center=np.array([0.0, 0.0, 1.0]), size=np.array([4.0, 0.2, 2.0]), yaw=0.3)
    T = yaw_transform(1.1, (2.0, -1.0, 0.0))
    src = node_geometry(frag([cut(wall, 0.5)]))
    ref = node_geometry(transform_fragment(T, frag([cut(wall, 0.8)])))
    R, t = _box_yaw_hypotheses(src, ref, np.array([[0, 0]]))
    err = [np.abs(R[i] - T[:3, :3]).max() + np.abs(t[i] - T[:3, 3]).max() for i in range(len(R))]
    assert min(err) < 1e-9
    assert np.abs(t[:4] - T[:3, 3]).max(axis=1).min() > 0.5  # the centre hypotheses are 0.6 m off


def test_overlay_conflicts_and_unseen_boxes_tell_a_right_transform_from_a_shifted_one():
    from sgalign_server.matching.verify import VerifyConfig, overlay_conflicts, unseen_boxes

    boxes = [Box(center=np.array([x, y, 0.4]), size=np.array([0.8, 0.8, 0.8])) for x, y in
             [(0, 0), (2, 0), (4, 0), (0, 2), (2, 2), (4, 2)]]
    labels = ["bed", "table", "sofa", "desk", "chair", "lamp"]
    room = Fragment(nodes=tuple(Node(f"o{i}", box=b, label=lab) for i, (b, lab) in enumerate(zip(boxes, labels))))
    T = yaw_transform(0.5, (1.0, 3.0, 0.0))
    g_src, g_ref = node_geometry(room), node_geometry(transform_fragment(T, room))
    sim = np.eye(6)  # each object is only like itself
    right = overlay_conflicts(T, g_src, g_ref, sim, labels, labels, VerifyConfig())
    assert right == (6, 0)
    shifted = T @ yaw_transform(0.0, (2.0, 0.0, 0.0))  # every object onto its neighbour along x
    alike, conflicting = overlay_conflicts(shifted, g_src, g_ref, sim, labels, labels, VerifyConfig())
    assert alike == 0 and conflicting == 4
    assert unseen_boxes(T, g_src, g_ref, 0.3) == (6, 0)  # everything put inside the other's extent is there
    bed = node_geometry(Fragment(nodes=room.nodes[:1]))
    assert unseen_boxes(T @ yaw_transform(0.0, (2.0, 2.0, 0.0)), bed, g_ref, 0.3) == (1, 0)  # onto the chair
    assert unseen_boxes(T @ yaw_transform(0.0, (1.0, 1.0, 0.0)), bed, g_ref, 0.3) == (1, 1)  # onto empty floor


def test_merge_links_need_more_than_the_overlap_question_and_the_evidence_verdict_recovers_it():
    """A merge link is judged by MERGE_VERIFY (more evidence, overlay and free-space checks); the
    overlap question by VerifyConfig's defaults (checks off). evidence_verdict re-judges a merge's
    verification by the lenient thresholds, as verify_pair under them would."""
    import dataclasses

    from sgalign_server.matching.global_map import MergeConfig
    from sgalign_server.matching.verify import MERGE_VERIFY, Verification, VerifyConfig, evidence_verdict

    lenient = VerifyConfig()
    assert MergeConfig().verify == MERGE_VERIFY
    assert (lenient.max_conflict_share, lenient.max_unseen_share) == (1.0, 1.0)  # checks off
    assert MERGE_VERIFY.min_evidence > lenient.min_evidence and MERGE_VERIFY.max_conflict_share < 1.0
    reg = Registration(np.eye(4), np.arange(3), 0.01, np.zeros(3), 0.5)
    three = tuple(Match(i, i, 0.9) for i in range(3))
    refused = Verification(three, three, reg, 0.6, 2.5, False)  # e.g. by MERGE_VERIFY's evidence
    assert evidence_verdict(refused, lenient) and not evidence_verdict(refused, MERGE_VERIFY)
    assert not evidence_verdict(dataclasses.replace(refused, verified=three[:2]), lenient)
    assert not evidence_verdict(dataclasses.replace(refused, registration=None), lenient)
    assert not evidence_verdict(dataclasses.replace(refused, alignment_score=0.3), lenient)
    assert evidence_verdict(dataclasses.replace(refused, alignment_score=float("nan")), lenient)  # geometry decides


def test_a_merge_link_scores_a_small_fragment_inside_a_big_one_both_ways():
    """SGAligner's score counts the source's hits over the REFERENCE's nodes: a 4-node fragment
    wholly inside a 20-node one scores 4/20 from the small side and is refused before any
    registration; MERGE_VERIFY takes the larger of the two directions and links them."""
    import dataclasses

    from sgalign_server.matching.verify import MERGE_VERIFY

    boxes = room(20, seed=3)
    big = frag(boxes)
    T = yaw_transform(0.7, [1.5, -2.0, 0.0])
    small = transform_fragment(T, frag(boxes[:4]))  # o0..o3 of the big one, in another frame
    rng = np.random.default_rng(0)
    emb_big = rng.normal(size=(20, 64))
    emb_small = emb_big[:4] + 0.05 * rng.normal(size=(4, 64))
    sim = cosine_similarity(emb_small, emb_big)
    kw = dict(src_embeddings=emb_small, ref_embeddings=emb_big)
    one_way = verify_pair(small, big, sim, dataclasses.replace(MERGE_VERIFY, symmetric_score=False), **kw)
    assert one_way.alignment_score == 4 / 20 and one_way.registration is None and not one_way.overlaps
    both = verify_pair(small, big, sim, MERGE_VERIFY, **kw)
    assert both.alignment_score == 4 / 20  # the reported score stays SGAligner's
    assert both.overlaps and [m.reference for m in both.verified] == [0, 1, 2, 3]
    assert np.allclose(np.asarray(both.registration.T), invert(T), atol=1e-6)
