"""scripts/seed_spread.py: one real `sgalign-server evaluate` per seed, and the spread of its figures."""

from __future__ import annotations

import importlib.util
import json

import pytest

from sgalign_server.cli import main as server_main
from shared_data import REPO


def _script():
    spec = importlib.util.spec_from_file_location("seed_spread", REPO / "scripts" / "seed_spread.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_spread_of_a_figure_over_seeds():
    s = _script()
    results = {2: {"mrr": 0.5, "registration": {"success_rate": 1.0}}, 0: {"mrr": 0.9, "registration": None},
               1: {"mrr": 0.7, "registration": {"success_rate": 0.5}, "merge_precision": True}}
    table = s.spread(results)
    assert table["mrr"] == {"per_seed": {0: 0.9, 1: 0.7, 2: 0.5}, "median": 0.7, "mean": pytest.approx(0.7),
                            "min": 0.5, "max": 0.9}
    assert table["registration.success_rate"]["per_seed"] == {1: 0.5, 2: 1.0}  # seed 0 has none
    assert "merge_precision" not in table  # a bool is not a figure
    assert s.figure({"a": {"b": 3}}, "a.b") == 3.0 and s.figure({"a": 1}, "a.b") is None


def test_each_seed_is_a_real_evaluate_run(tmp_path, capsys):
    pytest.importorskip("sgalign_server.data.synthetic")
    s = _script()
    out = tmp_path / "spread.json"
    args = ["--dataset", "synthetic", "--pairs", "2", "--model", "baseline"]
    assert s.main(["--seeds", "3", "4", "--jobs", "2", "--json", str(out), "--", *args]) == 0
    report = json.loads(out.read_text())
    assert report["seeds"] == [3, 4] and "--seed S" in report["command"]
    for seed in (3, 4):  # the same figures as evaluate run directly with that seed
        direct = tmp_path / f"direct{seed}.json"
        assert server_main(["evaluate", *args, "--seed", str(seed), "--json", str(direct)]) == 0
        assert report["figures"]["mrr"]["per_seed"][str(seed)] == json.loads(direct.read_text())["mrr"]
    printed = capsys.readouterr().out
    assert "seed 3" in printed and "median" in printed


def test_arguments_it_sets_itself_are_refused():
    s = _script()
    with pytest.raises(SystemExit, match="--seed is set per seed"):
        s.main(["--", "--dataset", "synthetic", "--seed", "1"])
    with pytest.raises(SystemExit, match="after '--'"):
        s.main(["--seeds", "1"])
    with pytest.raises(SystemExit, match="each seed once"):
        s.main(["--seeds", "1", "1", "--", "--dataset", "synthetic"])
