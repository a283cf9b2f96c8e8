"""`sgalign-server evaluate` end to end through the CLI entry point, writing JSON."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sgalign_server.cli import main

from layout_files import write_layouts

KEYS = {"dataset", "pairs", "modalities", "mrr", "hits@1", "hits@3", "hits@5", "pgm_mrr", "pgm_hits@1", "overlap",
        "registration", "encode_ms_per_fragment", "model", "seed", "command"}


def test_evaluate_synthetic_writes_json(tmp_path, capsys):
    pytest.importorskip("sgalign_server.data.synthetic", reason="the synthetic scene generator is not committed yet")
    out = tmp_path / "eval.json"
    rc = main(["evaluate", "--dataset", "synthetic", "--pairs", "3", "--seed", "1", "--json", str(out)])
    assert rc == 0
    result = json.loads(out.read_text())
    assert KEYS <= set(result)
    assert result["dataset"] == "synthetic" and result["seed"] == 1
    assert (result["positive_pairs"], result["negative_pairs"]) == (3, 3)
    from sgalign_server.model.encoder import load_encoder

    shipped = load_encoder()  # the default matcher is the shipped SGAligner++
    assert result["model"] == {"name": shipped.name, "version": shipped.version}
    assert result["modalities"]["source"] == "PMSTR"
    for key in ("mrr", "hits@1", "hits@3", "hits@5", "pgm_mrr", "pgm_hits@1"):
        assert 0.0 <= result[key] <= 1.0
    assert result["hits@1"] <= result["hits@3"] <= result["hits@5"]
    assert set(result["overlap"]) >= {"threshold", "precision", "recall", "f1", "auc"}
    assert set(result["overlap_verified"]) == {"threshold", "precision", "recall", "f1", "best_threshold_here",
                                               "best_f1_here", "verdict"}
    assert result["overlap_verified"]["verdict"] == "learned"  # the shipped model's, as the server answers
    assert set(result["overlap_verified_evidence_rules"]) == {"precision", "recall", "f1"}
    assert sum(row["verified_overlap"] for row in result["per_pair"]) <= len(result["per_pair"])
    # no --threshold: the shipped model's calibrated one, for both verdicts
    calibrated = shipped.meta["overlap_threshold"]
    assert result["overlap"]["threshold"] == result["overlap_verified"]["threshold"] == calibrated
    reg = result["registration"]
    assert reg is not None and 0.0 <= reg["success_rate"] <= 1.0
    assert result["encode_ms_per_fragment"] > 0
    assert "evaluate --dataset synthetic" in result["command"]
    assert "MRR (SGAligner)" in capsys.readouterr().out


def test_evaluate_layouts_folder_records_given_and_derived(tmp_path):
    folder = tmp_path / "layouts"
    write_layouts(folder)
    out = tmp_path / "eval.json"
    rc = main(["evaluate", "--dataset", "scannet-layouts", "--data", str(folder), "--split", "all", "--pairs", "4",
               "--json", str(out)])
    assert rc == 0
    result = json.loads(out.read_text())
    assert result["modalities"]["source"] == "STR"
    assert result["modalities"]["given"] == "S"
    assert set(result["modalities"]["derived"]) >= {"T", "R"}
    assert result["data"]["scans"] == 3
    assert result["anchors"] > 0 and 0.0 <= result["mrr"] <= 1.0
    # Same seed, same figures.
    out2 = tmp_path / "again.json"
    main(["evaluate", "--dataset", "scannet-layouts", "--data", str(folder), "--split", "all", "--pairs", "4",
          "--json", str(out2)])
    again = json.loads(out2.read_text())
    assert (again["mrr"], again["overlap"], again["registration"]) == (result["mrr"], result["overlap"],
                                                                        result["registration"])


def test_absent_modality_is_an_error_not_a_skip(tmp_path, capsys):
    folder = tmp_path / "layouts"
    write_layouts(folder, n_scans=2)
    rc = main(["evaluate", "--dataset", "scannet-layouts", "--data", str(folder), "--split", "all", "--pairs", "2",
               "--modalities", "P,S"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "--modalities" in err and "P" in err and "scannet-layouts" in err


def test_unknown_split_scans_and_missing_folder_are_errors(tmp_path, capsys):
    folder = tmp_path / "layouts"
    write_layouts(folder, n_scans=2)  # scene99x0: train split by the scene-number rule
    assert main(["evaluate", "--dataset", "scannet-layouts", "--data", str(folder), "--pairs", "2"]) == 2
    assert "--split" in capsys.readouterr().err
    assert main(["evaluate", "--dataset", "scannet-layouts", "--data", str(tmp_path / "nope"), "--pairs", "2"]) == 2
    assert "not a folder" in capsys.readouterr().err


def test_predicted_vs_ground_truth_mode(tmp_path):
    predicted = pytest.importorskip("sgalign_server.data.predicted", reason="predicted layouts not committed yet")
    gt, pred = tmp_path / "gt", tmp_path / "pred"
    write_layouts(gt)
    predicted.write_perturbed_layouts(gt, pred, seed=0)
    out = tmp_path / "eval.json"
    rc = main(["evaluate", "--dataset", "scannet-layouts", "--data", str(gt), "--ref-data", str(pred), "--split", "all",
               "--pairs", "3", "--json", str(out)])
    assert rc == 0
    result = json.loads(out.read_text())
    assert result["data"]["mode"] == "predicted-vs-ground-truth"
    assert result["positive_pairs"] == 3 and result["anchors"] > 0


def test_prepared_pairs_folder(tmp_path):
    pairs_dir = pytest.importorskip("sgalign_server.data.pairs_dir", reason="the pairs folder reader is not committed yet")
    from sgalign_client.io.scannet import load_scannet_layout
    from sgalign_server.data.protocol import make_pairs

    write_layouts(tmp_path / "layouts")
    scans = [load_scannet_layout(p) for p in sorted((tmp_path / "layouts").iterdir())]
    pairs_dir.write_pairs_dir(make_pairs(scans, 2, seed=0), tmp_path / "pairs")
    out = tmp_path / "eval.json"
    assert main(["evaluate", "--dataset", "pairs", "--data", str(tmp_path / "pairs"), "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert (result["positive_pairs"], result["negative_pairs"]) == (2, 2)
    assert result["modalities"]["source"] == "S" and result["registration"] is not None


def write_rscan(path: Path, object_ids: list[int], seed: int) -> None:
    """A 3RScan-layout structured array (made up here): 120 points per object, one shared frame."""
    from sgalign_client.io.rscan import RSCAN_DTYPE

    rng = np.random.default_rng(seed)
    rows = []
    for oid in object_ids:
        centre = np.array([np.cos(oid) * 2.0, np.sin(oid) * 2.0, 0.3 + 0.1 * oid])
        extent = 0.2 + 0.1 * (oid % 4)
        arr = np.zeros(120, dtype=RSCAN_DTYPE)
        pts = centre + rng.uniform(-extent, extent, (120, 3))
        arr["x"], arr["y"], arr["z"] = pts.T
        arr["objectId"], arr["globalId"], arr["NYU40"] = oid, oid, 1 + oid % 30
        rows.append(arr)
    np.save(path, np.concatenate(rows))


def test_3rscan_pair_repeats_the_transform_over_seeds(tmp_path):
    write_rscan(tmp_path / "a.npy", [1, 2, 3, 4, 5, 6], seed=0)
    write_rscan(tmp_path / "b.npy", [3, 4, 5, 6, 7, 8], seed=1)
    out = tmp_path / "eval.json"
    rc = main(["evaluate", "--dataset", "3rscan-pair", "--data", str(tmp_path / "a.npy"), "--ref-data",
               str(tmp_path / "b.npy"), "--pairs", "3", "--json", str(out)])
    assert rc == 0
    result = json.loads(out.read_text())
    assert (result["positive_pairs"], result["negative_pairs"]) == (3, 0)
    assert result["anchors"] == 3 * 4  # objects 3..6 are shared
    assert result["overlap"]["auc"] is None  # one class only: undefined, not made up
    assert result["registration"]["pairs"] == 3
