"""The learned merge verdict: the logistic fit, its features from a real verification, its storage."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest

from sgalign_client.geometry import transform_fragment, yaw_transform
from sgalign_server.encoding import merge_verdict
from sgalign_server.matching.similarity import cosine_similarity
from sgalign_server.matching.verdict import (
    FEATURES, MEASUREMENTS, VerdictModel, choose_l2, fit_verdict, verdict_features,
)
from sgalign_server.matching.verify import MERGE_VERIFY, verdict_measurements, verify_pair

from test_verify import frag, room


def examples(n: int = 400, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Features of made-up verifications: right transforms verify more matches with fewer conflicts."""
    rng = np.random.default_rng(seed)
    y = (rng.random(n) < 0.3).astype(float)
    X = rng.normal(size=(n, len(FEATURES)))
    X[:, FEATURES.index("log1p_verified")] += 4.0 * y
    X[:, FEATURES.index("conflict_share")] -= 3.0 * y
    return X, y


def test_fit_separates_right_from_wrong_and_is_deterministic():
    X, y = examples(1000)
    model = fit_verdict(X, y, model_version="v1")
    again = fit_verdict(X, y, model_version="v1")
    assert model == again
    Xt, yt = examples(seed=1)
    p = model.probability(Xt)
    assert p[yt == 1].mean() > 0.8 and p[yt == 0].mean() < 0.2
    w = dict(zip(FEATURES, model.weights))
    assert w["log1p_verified"] > 0 > w["conflict_share"]
    assert model.probability(Xt[:1]).shape == (1,) and model.accepts(Xt[0], 3) == bool(p[0] >= model.threshold)
    assert model.min_verified == 3 and not model.accepts(Xt[0], 2)
    assert model.with_threshold(0.3, min_verified=2).accepts(Xt[0], 2) == bool(p[0] >= 0.3)


def test_choose_l2_picks_the_lowest_held_out_loss_over_scenario_folds():
    X, y = examples(300)
    groups = np.arange(300) // 6  # six pairs per scenario
    l2, losses = choose_l2(X, y, groups, grid=(10.0, 1e-3))
    assert set(losses) == {10.0, 1e-3} and losses[1e-3] < losses[10.0] and l2 == 1e-3
    assert choose_l2(X, y, groups, grid=(1e-3,))[0] == 1e-3


def test_fit_refuses_bad_examples():
    X, y = examples(50)
    with pytest.raises(ValueError, match="both right and wrong"):
        fit_verdict(X, np.zeros(50))
    with pytest.raises(ValueError, match=rf"X must be \(n, {len(FEATURES)}\)"):
        fit_verdict(X[:, :5], y)


def test_a_model_round_trips_and_refuses_what_this_code_cannot_read():
    model = fit_verdict(*examples(), threshold=0.3, model_version="abc")
    assert VerdictModel.from_dict(model.to_dict()) == model
    assert model.with_threshold(0.7).threshold == 0.7 and model.with_threshold(0.7).weights == model.weights
    two = model.with_threshold(0.3, min_verified=2)
    assert VerdictModel.from_dict(two.to_dict()) == two and two.min_verified == 2
    old = {k: v for k, v in model.to_dict().items() if k != "min_verified"}  # written before it had one
    assert VerdictModel.from_dict(old).min_verified == 3
    with pytest.raises(ValueError, match="min_verified"):
        model.with_threshold(0.3, min_verified=0)
    with pytest.raises(ValueError, match="format"):
        VerdictModel.from_dict({**model.to_dict(), "format": 99})
    with pytest.raises(ValueError, match="features"):
        VerdictModel.from_dict({**model.to_dict(), "features": list(FEATURES[::-1])})
    with pytest.raises(ValueError, match="threshold"):
        model.with_threshold(1.0)


def test_features_are_the_measurements_and_their_products_with_the_points_share():
    kw = dict(verified_similarities=[0.9, 0.7], evidence=1.5, scores=(0.5, 0.8), overlay=(3, 1), inside=4, unseen=1,
              registration_confidence=0.6, registration_rmse=0.05, inliers=3, candidates=12, placed=(10, 5))
    boxes_only = verdict_features(**kw, points_share=0.0)
    m = len(MEASUREMENTS)
    assert boxes_only.shape == (len(FEATURES),) == (2 * m + 1,)
    got = dict(zip(FEATURES, boxes_only))
    assert got["log1p_verified"] == pytest.approx(np.log1p(2)) and got["score_max"] == 0.8
    assert got["similarity_mean"] == pytest.approx(0.8) and got["similarity_min"] == 0.7
    assert got["conflict_share"] == 0.25 and got["unseen_share"] == 0.25 and got["verified_share"] == 0.4
    assert not boxes_only[m:].any()
    half = verdict_features(**kw, points_share=0.5)
    np.testing.assert_array_equal(half[:m], boxes_only[:m])
    np.testing.assert_allclose(half[m + 1:], 0.5 * boxes_only[:m])
    none = verdict_features(**{**kw, "verified_similarities": []}, points_share=0.0)
    assert dict(zip(FEATURES, none))["similarity_mean"] == 0.0


def _pair():
    boxes = room(14, seed=5)
    T = yaw_transform(1.1, (2.0, -1.0, 0.0))
    src, ref = frag(boxes[:10]), transform_fragment(T, frag(boxes[3:]))  # o3..o9 shared
    rng = np.random.default_rng(1)
    base = rng.normal(size=(14, 32))
    es, er = base[:10] + 0.05 * rng.normal(size=(10, 32)), base[3:] + 0.05 * rng.normal(size=(11, 32))
    return src, ref, es, er


def test_verify_pair_with_a_learned_verdict_decides_by_its_probability():
    from sgalign_server.matching.box_registration import node_geometry

    src, ref, es, er = _pair()
    sim = cosine_similarity(es, er)
    rules = verify_pair(src, ref, sim, MERGE_VERIFY, src_embeddings=es, ref_embeddings=er)
    assert rules.overlaps and len(rules.verified) == 7
    x, overlay = verdict_measurements(rules, src, ref, node_geometry(src), node_geometry(ref), sim,
                                      rules.alignment_score, MERGE_VERIFY)
    assert dict(zip(FEATURES, x))["log1p_verified"] == pytest.approx(np.log1p(7)) and overlay[0] >= 5
    # a model that reads the verified count only: log1p(7) = 2.08 >> its mean 1.0
    w = [0.0] * len(FEATURES)
    w[FEATURES.index("log1p_verified")] = 5.0
    model = VerdictModel((1.0,) * len(FEATURES), (1.0,) * len(FEATURES), tuple(w), 0.0, 0.5)
    learned = verify_pair(src, ref, sim, dataclasses.replace(MERGE_VERIFY, verdict=model), src_embeddings=es,
                          ref_embeddings=er)
    assert learned.overlaps and learned.verified == rules.verified and learned.overlay == overlay
    assert float(model.probability(x)) > 0.99
    strict = dataclasses.replace(MERGE_VERIFY, verdict=model.with_threshold(0.999999))
    assert not verify_pair(src, ref, sim, strict, src_embeddings=es, ref_embeddings=er).overlaps
    too_few = dataclasses.replace(MERGE_VERIFY, verdict=model.with_threshold(0.5, min_verified=8))  # its own minimum
    assert not verify_pair(src, ref, sim, too_few, src_embeddings=es, ref_embeddings=er).overlaps
    rules_minimum = dataclasses.replace(MERGE_VERIFY, verdict=model, min_verified=8)  # the rules' knob: not its
    assert verify_pair(src, ref, sim, rules_minimum, src_embeddings=es, ref_embeddings=er).overlaps


class _Encoder:
    def __init__(self, version: str, meta: dict):
        self.version, self.meta = version, meta


def test_merge_verdict_is_read_from_the_checkpoint_meta_for_its_model_version_only(caplog):
    model = fit_verdict(*examples(), threshold=0.3, model_version="abc")
    assert merge_verdict(_Encoder("abc", {"merge_verdict": model.to_dict()})) == model
    assert merge_verdict(_Encoder("abc", {})) is None
    with caplog.at_level(logging.WARNING):
        assert merge_verdict(_Encoder("other", {"merge_verdict": model.to_dict()})) is None
    assert "fitted for model abc" in caplog.text
    older = {**model.to_dict(), "features": list(FEATURES[:-1]), "mean": list(model.mean[:-1])}  # other code's features
    with caplog.at_level(logging.WARNING):
        assert merge_verdict(_Encoder("abc", {"merge_verdict": older})) is None
    assert "cannot be used" in caplog.text and "fit-verdict" in caplog.text


def test_boosted_trees_evaluate_as_scikit_learn_does_and_read_what_a_weighted_sum_cannot():
    from sklearn.ensemble import HistGradientBoostingClassifier

    from sgalign_server.matching.verdict import TREE_PARAMS, fit_tree_verdict

    X, y = examples(1000)
    # An interaction no weighted sum holds: right when two measurements lie on the same side of 0 (an XOR).
    a, b = FEATURES.index("evidence"), FEATURES.index("unseen_share")
    y = ((X[:, a] > 0) == (X[:, b] > 0)).astype(float)
    trees = fit_tree_verdict(X, y, model_version="v1", min_verified=2)
    assert trees == fit_tree_verdict(X, y, model_version="v1", min_verified=2)  # deterministic
    Xt, _ = examples(seed=1)
    Xt[:5, a] = np.nan  # a missing measurement follows the side scikit-learn sends it to
    clf = HistGradientBoostingClassifier(random_state=0, early_stopping=False, **TREE_PARAMS).fit(X, y)
    np.testing.assert_allclose(trees.probability(Xt), clf.predict_proba(Xt)[:, 1], rtol=0, atol=1e-12)
    yt = ((Xt[5:, a] > 0) == (Xt[5:, b] > 0))
    assert ((trees.probability(Xt[5:]) >= 0.5) == yt).mean() > 0.9
    assert ((fit_verdict(X, y).probability(Xt[5:]) >= 0.5) == yt).mean() < 0.7  # no weighted sum holds an XOR
    assert trees.probability(Xt[0]).shape == () and trees.probability(Xt[:3]).shape == (3,)
    assert trees.accepts(Xt[6], 2) == bool(trees.probability(Xt[6]) >= 0.5) and not trees.accepts(Xt[6], 1)


def test_boosted_trees_round_trip_and_refuse_what_this_code_cannot_read():
    from sgalign_server.matching.verdict import TREE_FORMAT, TreeVerdict, fit_tree_verdict, verdict_from_dict

    X, y = examples()
    trees = fit_tree_verdict(X, y, threshold=0.3, model_version="abc", min_verified=2)
    d = trees.to_dict()
    assert d["format"] == TREE_FORMAT and verdict_from_dict(d) == trees and TreeVerdict.from_dict(d) == trees
    np.testing.assert_array_equal(verdict_from_dict(d).probability(X), trees.probability(X))
    logistic = fit_verdict(X, y, threshold=0.3)
    assert verdict_from_dict(logistic.to_dict()) == logistic  # format 1 stays readable
    assert trees.with_threshold(0.6).threshold == 0.6 and trees.with_threshold(0.6).value == trees.value
    with pytest.raises(ValueError, match="features"):
        verdict_from_dict({**d, "features": list(FEATURES[::-1])})
    with pytest.raises(ValueError, match="threshold"):
        trees.with_threshold(0.0)
    with pytest.raises(ValueError, match="min_verified"):
        trees.with_threshold(0.3, min_verified=0)
    with pytest.raises(ValueError, match="format"):
        TreeVerdict.from_dict({**d, "format": 1})
    bad = [dict(t) for t in d["trees"]]
    bad[0] = {**bad[0], "left": [len(bad[0]["left"]) + 5] + bad[0]["left"][1:]}
    with pytest.raises(ValueError, match="tree 0, node 0: a feature or child out of range"):
        verdict_from_dict({**d, "trees": bad})
    bad[0] = {**d["trees"][0], "value": d["trees"][0]["value"][:-1]}
    with pytest.raises(ValueError, match="tree 0: node arrays of different lengths"):
        verdict_from_dict({**d, "trees": bad})


def test_cross_validated_log_loss_prefers_the_trees_on_an_interaction():
    from sgalign_server.matching.verdict import cross_validated_log_loss, fit_tree_verdict

    X, _ = examples(600)
    a, b = FEATURES.index("evidence"), FEATURES.index("unseen_share")
    y = ((X[:, a] > 0) == (X[:, b] > 0)).astype(float)
    groups = np.arange(600) // 6
    assert cross_validated_log_loss(fit_tree_verdict, X, y, groups) < cross_validated_log_loss(fit_verdict, X, y, groups)
