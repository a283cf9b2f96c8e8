"""`sgalign-server evaluate --task merge` end to end through the CLI, on generated and layout scenarios."""

from __future__ import annotations

import json

from sgalign_server.cli import main

from layout_files import write_layouts

KEYS = {"merge_precision", "merge_recall", "posed_share", "median_pose_rotation_deg", "median_pose_translation_m",
        "mixed_map", "scenarios", "fragments", "command"}


def test_merge_task_on_synthetic_scenarios_writes_json(tmp_path, capsys):
    out = tmp_path / "merge.json"
    assert main(["evaluate", "--task", "merge", "--dataset", "synthetic", "--pairs", "2", "--modalities", "S,T",
                 "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert KEYS <= set(result) and result["task"] == "merge" and result["modalities"] == "ST"
    assert result["scenarios"] == 2 and 6 <= result["fragments"] <= 10  # 3 to 5 fragments each
    assert 0.0 <= result["merge_precision"] <= 1.0 and 0.0 < result["posed_share"] <= 1.0
    assert result["mixed_map"]["scans"] == 2
    assert "merge precision / recall" in capsys.readouterr().out


def test_merge_task_on_layouts_counts_false_merges_across_places(tmp_path):
    folder = tmp_path / "layouts"
    write_layouts(folder, n_scans=3)
    out = tmp_path / "merge.json"
    assert main(["evaluate", "--task", "merge", "--dataset", "scannet-layouts", "--data", str(folder),
                 "--split", "all", "--pairs", "3", "--json", str(out)]) == 0
    mixed = json.loads(out.read_text())["mixed_map"]
    assert mixed["scans"] == 3 and mixed["false_merges_across_scans"] >= 0


def test_merge_task_refuses_pair_only_datasets(capsys):
    assert main(["evaluate", "--task", "merge", "--dataset", "pairs", "--pairs", "2"]) != 0
    assert "'pairs' has no merge scenarios" in capsys.readouterr().err
