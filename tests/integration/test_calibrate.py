"""`sgalign-server calibrate`: the overlap threshold is chosen on validation scans, written into
the checkpoint's meta without changing the model version, and used by `evaluate` by default."""

from __future__ import annotations

import json
import shutil

from sgalign_server.cli import main
from sgalign_server.evaluate import model_threshold
from sgalign_server.model.encoder import load_encoder, shipped_weights_path

from layout_files import write_layouts


def test_calibrate_writes_the_threshold_and_keeps_the_version(tmp_path, capsys):
    weights = tmp_path / "model.pt"
    shutil.copy(shipped_weights_path(), weights)
    before = load_encoder(weights)
    layouts = tmp_path / "layouts"
    write_layouts(layouts, n_scans=4, n_objects=20, first_scene=9907, scene_step=10)  # validation scans
    assert main(["calibrate", "--model", str(weights), "--pairs", "3", "--data", str(layouts)]) == 0
    after = load_encoder(weights)
    assert after.version == before.version
    t = after.meta["overlap_threshold"]
    assert 0.0 < t < 1.0 and model_threshold(after) == t
    assert after.meta["calibration"]["split"] == "validation" and after.meta["calibration"]["pairs"] == 3
    assert "overlap threshold" in capsys.readouterr().out

    out = tmp_path / "eval.json"
    assert main(["evaluate", "--dataset", "scannet-layouts", "--data", str(layouts), "--pairs", "2", "--model",
                 str(weights), "--json", str(out)]) == 0
    assert json.loads(out.read_text())["overlap"]["threshold"] == t


def test_evaluate_points_flag_sets_the_point_resolution(tmp_path):
    out = tmp_path / "eval.json"
    assert main(["evaluate", "--dataset", "synthetic", "--pairs", "2", "--points", "64", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["points_per_object"] == 64 and "--points 64" in result["command"]
