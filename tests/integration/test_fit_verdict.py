"""`sgalign-server fit-verdict`: examples from train-scan scenarios, the threshold on validation
scenarios, the verdict written into the checkpoint's meta (version unchanged) and used by
`evaluate --task merge`; the examples' labels."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from sgalign_server.cli import main
from sgalign_server.encoding import merge_verdict
from sgalign_server.fit_verdict import _Encoded, choose_threshold, merge_scenarios, pair_examples
from sgalign_server.matching.baseline import BaselineEncoder
from sgalign_server.matching.verdict import FEATURES
from sgalign_server.matching.verify import MERGE_VERIFY
from sgalign_server.model.encoder import load_encoder, shipped_weights_path

from layout_files import write_layouts


def test_examples_label_right_transforms_and_never_pairs_of_other_places():
    scenarios = merge_scenarios("synthetic", "all", 4, 3)
    seen = []
    ex = pair_examples(scenarios, _Encoded(BaselineEncoder()).of(scenarios), MERGE_VERIFY, 3, label="transform",
                       progress=lambda done, total: seen.append((done, total)))
    assert seen[-1] == (4, 4) and len(seen) == 4
    assert ex.X.shape == (len(ex.y), len(FEATURES)) and np.isfinite(ex.X).all()
    assert ex.counts[("same place", "right")] == int(ex.y.sum()) > 0
    assert ex.counts[("other place", "right")] == 0 and ex.counts[("other place", "wrong")] > 0


def test_links_label_adds_pairs_whose_node_links_are_right():
    """label="links": the same examples (features, order); every right transform stays right, pairs of
    other places stay wrong, and pairs whose transform misses 0.2 m but whose merge links join the
    same objects become right (here 9 -> 14)."""
    scenarios = merge_scenarios("synthetic", "all", 4, 3)
    encoded = _Encoded(BaselineEncoder())
    by_transform = pair_examples(scenarios, encoded.of(scenarios), MERGE_VERIFY, 3, label="transform")
    by_links = pair_examples(scenarios, encoded.of(scenarios), MERGE_VERIFY, 3, label="links")
    np.testing.assert_array_equal(by_links.X, by_transform.X)
    assert (by_links.y >= by_transform.y).all() and by_links.y.sum() > by_transform.y.sum()
    assert by_links.counts[("other place", "right")] == 0
    with pytest.raises(ValueError, match="label must be one of"):
        pair_examples(scenarios[:1], encoded.of(scenarios), MERGE_VERIFY, 3, label="pose")


def test_fit_verdict_writes_the_verdict_and_evaluate_uses_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("PYTHONHASHSEED", "0")  # else the command re-executes itself with it (as train does)
    weights = tmp_path / "model.pt"
    shutil.copy(shipped_weights_path(), weights)
    before = load_encoder(weights)
    layouts = tmp_path / "layouts"
    write_layouts(layouts, n_scans=4, n_objects=20, first_scene=9900, scene_step=1, seed=1)  # 9900-02 train, 03 test
    write_layouts(layouts, n_scans=2, n_objects=20, first_scene=9907, scene_step=10, seed=2)  # validation
    assert main(["fit-verdict", "--model", str(weights), "--data", str(layouts), "--scenarios", "3", "--synthetic", "2",
                 "--validation", "2", "--validation-seeds", "0", "1", "--workers", "1"]) == 0
    out = capsys.readouterr().out
    assert "threshold 0." in out and "wrote the merge verdict" in out and "validation scenarios of seeds 0, 1" in out
    after = load_encoder(weights)
    assert after.version == before.version
    verdict = merge_verdict(after)
    assert verdict is not None and verdict.model_version == after.version
    record = after.meta["merge_verdict"]
    assert len(record["validation"]) >= 2 and "--scenarios 3" in record["command"]
    assert "--validation 2 --validation-seeds 0 1 --min-precision 0.99" in record["command"]
    for row in record["validation"]:  # both seeds' node pairs pooled, their mixed maps' false merges summed
        assert [r["seed"] for r in row["seeds"]] == [0, 1]
        assert row["false_merges_mixed_map"] == sum(r["false_merges_mixed_map"] for r in row["seeds"])
        true = sum(r["true"] for r in row["seeds"])
        assert true > 0 and row["recall"] == pytest.approx(sum(r["correct"] for r in row["seeds"]) / true)
    assert verdict.threshold == choose_threshold(record["validation"], 0.99)

    # --threshold-only: the same trees, the threshold chosen again (here on seeds 2 and 3, one worker process
    # each), both commands kept
    assert main(["fit-verdict", "--model", str(weights), "--data", str(layouts), "--validation", "2",
                 "--validation-seeds", "2", "3", "--thresholds", "0.6", "0.2", "--min-precision", "0.5", "--threshold-only",
                 "--workers", "2"]) == 0
    assert "choosing the threshold of the checkpoint's verdict again" in capsys.readouterr().out
    again = load_encoder(weights).meta["merge_verdict"]
    assert again["trees"] == record["trees"] and again["command"] == record["command"]
    assert again["threshold_command"].endswith("--threshold-only --validation 2 --validation-seeds 2 3 --thresholds 0.2 0.6 "
                                               f"--min-precision 0.5 --data {layouts}")
    assert [r["threshold"] for r in again["validation"]] == [0.2, 0.6]
    assert [r["seed"] for r in again["validation"][0]["seeds"]] == [2, 3]
    assert again["threshold"] == choose_threshold(again["validation"], 0.5)
    assert "--min-verified 2 --label links" in record["command"] and verdict.min_verified == 2
    assert record["examples"]["same place / right"] > 0
    assert record["kind"] == "boosted trees" and "--kind trees" in record["command"]  # the default
    assert set(record["held_out_log_loss"]) == {"logistic", "trees"}

    result = tmp_path / "merge.json"
    assert main(["evaluate", "--task", "merge", "--dataset", "scannet-layouts", "--data", str(layouts), "--split",
                 "validation", "--pairs", "2", "--model", str(weights), "--json", str(result)]) == 0
    assert json.loads(result.read_text())["merge_verdict"] == f"learned (threshold {again['threshold']})"
    assert main(["evaluate", "--task", "merge", "--dataset", "scannet-layouts", "--data", str(layouts), "--split",
                 "validation", "--pairs", "2", "--model", str(weights), "--merge-verdict", "evidence",
                 "--json", str(result)]) == 0
    assert json.loads(result.read_text())["merge_verdict"] == "evidence"


def test_fit_verdict_kind_logistic_writes_a_logistic_regression(tmp_path, capsys, monkeypatch):
    from sgalign_server.matching.verdict import VerdictModel

    monkeypatch.setenv("PYTHONHASHSEED", "0")
    weights = tmp_path / "model.pt"
    shutil.copy(shipped_weights_path(), weights)
    layouts = tmp_path / "layouts"
    write_layouts(layouts, n_scans=4, n_objects=20, first_scene=9900, scene_step=1, seed=1)
    write_layouts(layouts, n_scans=2, n_objects=20, first_scene=9907, scene_step=10, seed=2)
    assert main(["fit-verdict", "--model", str(weights), "--data", str(layouts), "--scenarios", "3", "--synthetic", "2",
                 "--validation", "2", "--workers", "1", "--kind", "logistic"]) == 0
    assert "fitted a logistic regression" in capsys.readouterr().out
    after = load_encoder(weights)
    assert isinstance(merge_verdict(after), VerdictModel)
    record = after.meta["merge_verdict"]
    assert record["format"] == 1 and "--kind logistic" in record["command"] and set(record["held_out_log_loss"]) == {"logistic"}


def test_fit_verdict_refuses_bad_arguments(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("PYTHONHASHSEED", "0")
    assert main(["fit-verdict", "--model", str(tmp_path / "missing.pt")]) == 2
    assert "does not exist" in capsys.readouterr().err
    weights = tmp_path / "model.pt"
    shutil.copy(shipped_weights_path(), weights)
    assert main(["fit-verdict", "--model", str(weights), "--validation", "0"]) == 2
    assert "--validation: must be positive" in capsys.readouterr().err
    assert main(["fit-verdict", "--model", str(weights), "--min-precision", "1.5"]) == 2
    assert "--min-precision: must lie in (0, 1]" in capsys.readouterr().err
    assert main(["fit-verdict", "--model", str(weights), "--min-verified", "0"]) == 2
    assert "--min-verified: must be >= 1" in capsys.readouterr().err
    assert main(["fit-verdict", "--model", str(weights), "--validation-seeds", "1", "1"]) == 2
    assert "--validation-seeds: repeated seeds" in capsys.readouterr().err
    assert main(["fit-verdict", "--model", str(weights), "--thresholds", "0.3", "1.2"]) == 2
    assert "--thresholds: each must lie in [0, 1]" in capsys.readouterr().err
    from sgalign_server.model.checkpoint import update_meta

    update_meta(weights, {"merge_verdict": None})
    assert main(["fit-verdict", "--model", str(weights), "--threshold-only"]) == 2
    assert "holds no merge verdict fitted for its version" in capsys.readouterr().err


def test_choose_threshold_keeps_precision_and_clean_mixed_maps_then_takes_the_best_recall():
    rows = [{"threshold": 0.1, "precision": 0.995, "recall": 0.97, "false_merges_mixed_map": 3},  # a false merge
            {"threshold": 0.2, "precision": 0.985, "recall": 0.96, "false_merges_mixed_map": 0},  # precision short
            {"threshold": 0.3, "precision": 0.992, "recall": 0.95, "false_merges_mixed_map": 0},
            {"threshold": 0.4, "precision": 0.999, "recall": 0.95, "false_merges_mixed_map": 0},  # recall tie: higher
            {"threshold": 0.5, "precision": None, "recall": 0.0, "false_merges_mixed_map": 0}]  # links nothing
    assert choose_threshold(rows, 0.99) == 0.4
    assert choose_threshold(rows, 0.98) == 0.2
    assert choose_threshold(rows[:2], 0.999) == 0.1  # none qualifies: the highest precision
    with pytest.raises(ValueError, match="no thresholds"):
        choose_threshold([], 0.99)


def test_pointcloud_scenarios_carry_points_only_and_give_examples():
    """--pointcloud's source: synthetic scenarios whose objects keep their point clouds alone (no
    box, mesh, text or label), and collect() turns them into registered examples."""
    from sgalign_server.fit_verdict import collect

    scenarios = merge_scenarios("synthetic", "all", 2, 3, modalities="P")
    nodes = [n for s in scenarios for f in s.fragments for n in f.nodes]
    assert nodes and all(n.points is not None and n.box is None and n.mesh is None and n.caption is None
                         and n.label is None for n in nodes)
    both = collect([("synthetic", "all", 2), ("synthetic", "all", 2, "P")], 3, "baseline", progress=lambda m: None)
    alone = collect([("synthetic", "all", 2)], 3, "baseline", progress=lambda m: None)
    assert len(both.y) > len(alone.y) and set(np.unique(both.groups)) > set(np.unique(alone.groups))
