"""`sgalign-server calibrate`: the overlap threshold is chosen on validation scans, written into
the checkpoint's meta without changing the model version, and used by `evaluate` by default."""

from __future__ import annotations

import json
import shutil

import numpy as np

from sgalign_server.cli import main
from sgalign_server.evaluate import model_threshold
from sgalign_server.model.encoder import load_encoder, shipped_weights_path


def _validation_layouts(folder, n_scans=4, n_objects=20, seed=0):
    """Made-up ScanNet-style layouts whose scene numbers end in 7 (the validation split)."""
    rng = np.random.default_rng(seed)
    labels = ["chair", "table", "lamp", "bed", "shelf", "sofa", "desk", "cabinet"]
    folder.mkdir(parents=True)
    for s in range(n_scans):
        objects = []
        for i in range(n_objects):
            size = rng.uniform(0.2, 1.5, 3)
            centre = np.array([*rng.uniform(-3, 3, 2), size[2] / 2])
            objects.append({"id": i, "label": labels[int(rng.integers(len(labels)))], "bbox_center": centre.tolist(),
                            "bbox_size": size.tolist(), "rgb": rng.integers(0, 255, 3).tolist()})
        scene = f"scene{9907 + 10 * s:04d}_00"
        (folder / f"{scene}.json").write_text(json.dumps({"scene": scene, "objects": objects}))


def test_calibrate_writes_the_threshold_and_keeps_the_version(tmp_path, capsys):
    weights = tmp_path / "model.pt"
    shutil.copy(shipped_weights_path(), weights)
    before = load_encoder(weights)
    layouts = tmp_path / "layouts"
    _validation_layouts(layouts)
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
