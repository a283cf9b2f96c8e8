"""Metrics on hand-computed cases: ranks with ties, pooled vs per-pair, alignment score, AUC, registration."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from sgalign_client.geometry import yaw_transform
from sgalign_server.matching import metrics as M


def unit(*angles_deg: float) -> np.ndarray:
    """2-D unit vectors at the given angles: cosine similarity = cos(angle difference)."""
    a = np.radians(angles_deg)
    return np.stack([np.cos(a), np.sin(a)], axis=1)


def test_sgaligner_ranks_count_source_nodes_as_candidates():
    # src 0 at 0 deg, src 1 at 10 deg; ref 0 at 20 deg (partner of src 0), ref 1 at 90 deg.
    src, ref = unit(0, 10), unit(20, 90)
    # For src 0: candidates src 1 (cos 10) beats ref 0 (cos 20) -> rank 2. For src 1 -> ref 1:
    # candidates src 0 (cos 10), ref 0 (cos 10) both ahead -> rank 3.
    assert M.sgaligner_ranks(src, ref, [[0, 0], [1, 1]]).tolist() == [2, 3]
    # SG-PGM: reference nodes only -> src 0 ranks ref 0 first; src 1 ranks ref 0 (10) ahead of ref 1 (80).
    assert M.pgm_ranks(src, ref, [[0, 0], [1, 1]]).tolist() == [1, 2]


def test_ties_count_pessimistically():
    src = unit(0, 0)  # two identical source nodes
    ref = unit(0, 0)
    # src 0 -> ref 0: src 1 and ref 1 tie with the partner -> both ahead -> rank 3.
    assert M.sgaligner_ranks(src, ref, [[0, 0]]).tolist() == [3]
    assert M.pgm_ranks(src, ref, [[0, 0]]).tolist() == [2]
    # A constant matcher ranks last, never first.
    same = np.ones((4, 3))
    assert M.pgm_ranks(same, same, [[0, 0], [1, 1]]).tolist() == [4, 4]


def test_ranks_of_empty_anchor_set_and_bad_index():
    assert M.sgaligner_ranks(unit(0), unit(0), np.zeros((0, 2))).shape == (0,)
    with pytest.raises(ValueError, match="out of range"):
        M.pgm_ranks(unit(0), unit(0), [[0, 1]])


def test_rank_metrics_hand_computed():
    m = M.rank_metrics(np.array([1, 2, 4, 10]))
    assert m.mrr == pytest.approx((1 + 0.5 + 0.25 + 0.1) / 4)
    assert m.hits == {1: 0.25, 3: 0.5, 5: 0.75}
    assert m.n == 4
    assert math.isnan(M.rank_metrics(np.zeros(0)).mrr)


def test_pooled_differs_from_per_pair():
    pair_a, pair_b = np.array([1, 1, 1]), np.array([2])
    pooled = M.pooled_rank_metrics([pair_a, pair_b])
    per = M.per_pair_rank_metrics([pair_a, pair_b, np.zeros(0)])  # a negative pair has no anchors
    assert pooled.mrr == pytest.approx((3 + 0.5) / 4)
    assert pooled.hits[1] == pytest.approx(0.75)
    assert per.mrr == pytest.approx((1.0 + 0.5) / 2)
    assert per.hits[1] == pytest.approx(0.5)
    assert per.n == 2


def test_alignment_score_counts_source_nodes_whose_neighbour_is_reference():
    # src 0 near ref 0; src 1 nearer to src 2 than to any reference node; src 2 near ref 1.
    src = unit(0, 100, 105)
    ref = unit(2, 106, 200)
    # src 0: best src 100 deg away, best ref 2 deg -> hit. src 1: src 2 at 5 deg, ref 1 at 6 -> miss.
    # src 2: src 1 at 5, ref 1 at 1 -> hit. a = 2 / N_ref = 2 / 3.
    assert M.alignment_score(src, ref) == pytest.approx(2 / 3)


def test_alignment_score_is_bounded_and_ties_go_against_overlap():
    src = unit(0, 30, 60, 90)
    ref = unit(1)  # four hits over one reference node saturates at 1
    assert M.alignment_score(src, ref) == 1.0
    tied = unit(0, 0)
    assert M.alignment_score(tied, unit(0)) == 0.0  # src twin ties with the reference node
    assert M.alignment_score(np.zeros((0, 2)), ref) == 0.0


def test_one_alignment_query_scores_many_references_as_each_alone():
    from sgalign_server.matching.similarity import cosine_similarity

    rng = np.random.default_rng(5)
    src = rng.normal(size=(12, 16)).astype(np.float32)
    refs = [rng.normal(size=(n, 16)).astype(np.float32) for n in (9, 1, 0, 30)] + [src[:4] * 3.0]
    query = M.AlignmentQuery(src)
    for ref in refs + refs[::-1]:  # reused in any order: nothing of one reference stays behind
        score, sim = query.score(ref)
        assert score == M.alignment_score(src, ref)
        np.testing.assert_array_equal(sim, cosine_similarity(src, ref))
    assert query.score(refs[-1])[0] == pytest.approx(4 / 4)  # its own (scaled) rows: every hit
    assert M.AlignmentQuery(src[:1]).score(refs[0])[0] == pytest.approx(1 / 9)  # alone: always a hit


def brute_force_auc(scores, labels) -> float:
    pos = [s for s, y in zip(scores, labels) if y]
    neg = [s for s, y in zip(scores, labels) if not y]
    total = sum(1.0 if p > n else 0.5 if p == n else 0.0 for p, n in itertools.product(pos, neg))
    return total / (len(pos) * len(neg))


def test_auc_matches_brute_force_with_ties():
    rng = np.random.default_rng(3)
    for _ in range(20):
        n = int(rng.integers(2, 40))
        scores = rng.integers(0, 5, n) / 4.0  # many ties
        labels = rng.random(n) < 0.5
        if labels.all() or not labels.any():
            continue
        assert M.roc_auc(scores, labels) == pytest.approx(brute_force_auc(scores, labels))
    assert M.roc_auc([0.1, 0.9], [False, True]) == 1.0
    assert M.roc_auc([0.5, 0.5], [False, True]) == 0.5
    assert M.roc_auc([0.3, 0.4], [True, True]) is None


def test_overlap_metrics_hand_computed():
    scores = [0.9, 0.6, 0.4, 0.7, 0.2, 0.5]
    labels = [True, True, True, False, False, False]
    m = M.overlap_metrics(scores, labels, threshold=0.5)  # predicted: 0.9, 0.6, 0.7, 0.5
    assert (m.precision, m.recall) == (pytest.approx(2 / 4), pytest.approx(2 / 3))
    assert m.f1 == pytest.approx(2 * 0.5 * (2 / 3) / (0.5 + 2 / 3))
    assert m.auc == pytest.approx(brute_force_auc(scores, labels))
    nothing = M.overlap_metrics([0.1, 0.2], [True, False], threshold=0.5)
    assert (nothing.precision, nothing.recall, nothing.f1) == (0.0, 0.0, 0.0)


def test_registration_error_and_success():
    T_true = yaw_transform(0.5, (1.0, 2.0, 0.0))
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    exact = M.registration_error(T_true, T_true, pts)
    assert exact.rmse == pytest.approx(0.0) and exact.rre_deg == pytest.approx(0.0, abs=1e-6) and exact.success
    shifted = T_true.copy()
    shifted[:3, 3] += [0.3, 0.0, 0.0]
    e = M.registration_error(shifted, T_true, pts)
    assert e.rmse == pytest.approx(0.3) and e.rte_m == pytest.approx(0.3) and not e.success
    turned = yaw_transform(0.5 + math.radians(10), (1.0, 2.0, 0.0))
    assert M.registration_error(turned, T_true, pts).rre_deg == pytest.approx(10.0)


def test_registration_summary_counts_missing_estimates_as_failures():
    good = M.RegistrationError(0.05, 1.0, 0.05)
    bad = M.RegistrationError(0.5, 20.0, 0.4)
    s = M.summarise_registration([good, bad, None, good])
    assert s.success_rate == 0.5 and s.n == 4 and s.n_estimated == 3
    assert s.median_rre_deg == pytest.approx((1.0 + 20.0) / 2)  # sorted: 1, 1, 20, inf
    assert M.summarise_registration([None, None]) is None
    assert M.summarise_registration([good, None, None]).median_rte_m is None  # median is infinite


def test_best_threshold_maximises_f1_between_samples():
    from sgalign_server.matching.metrics import best_threshold

    scores = [0.9, 0.8, 0.7, 0.65, 0.4, 0.3]
    labels = [True, True, True, False, True, False]
    best = best_threshold(scores, labels)
    # accepting >= 0.4 gives P 4/5, R 1, F1 0.889; >= 0.7 gives P 1, R 3/4, F1 0.857
    assert math.isclose(best.f1, 8 / 9) and math.isclose(best.threshold, 0.35)
    assert best_threshold([0.2, 0.9], [False, True]).threshold == pytest.approx(0.55)
    with pytest.raises(ValueError):
        best_threshold([], [])


def test_best_threshold_with_a_gate_scores_the_combined_verdict():
    from sgalign_server.matching.metrics import best_threshold

    scores = [0.9, 0.8, 0.6, 0.45]
    labels = [True, True, False, True]
    gate = [True, True, False, True]  # verification rejects the 0.6 look-alike
    best = best_threshold(scores, labels, gate)
    assert best.f1 == 1.0 and best.threshold <= 0.45  # accepting down to 0.45 loses nothing
    assert math.isclose(best_threshold(scores, labels).f1, 6 / 7)  # the score alone: P 3/4, R 1
