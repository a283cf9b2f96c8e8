"""scripts/merge_wrong_audit.py: it builds evaluate --task merge's maps and finds exactly the wrong
pairs evaluate counts."""

from __future__ import annotations

import importlib.util
import json
import re

from sgalign_server.cli import main as server_main
from shared_data import REPO, data_path


def test_the_audit_classifies_every_wrong_pair_that_evaluate_counts(tmp_path, capsys):
    data_path("scannet-layouts", "train")
    spec = importlib.util.spec_from_file_location("merge_wrong_audit", REPO / "scripts" / "merge_wrong_audit.py")
    audit = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(audit)
    assert audit.main(["--split", "validation", "--scenarios", "6", "--seed", "0", "--model", "baseline"]) == 0
    out = capsys.readouterr().out
    merged, wrong = map(int, re.search(r"(\d+) merged node pairs, (\d+) wrong", out).groups())
    classified = sum(int(line.split()[0]) for line in out.splitlines()[1:] if line.strip()[:1].isdigit())
    assert wrong > 0 and classified == wrong  # seed 0: five wrong pairs to classify

    result = tmp_path / "merge.json"
    assert server_main(["evaluate", "--task", "merge", "--dataset", "scannet-layouts", "--split", "validation",
                        "--pairs", "6", "--seed", "0", "--model", "baseline", "--json", str(result)]) == 0
    pairs = json.loads(result.read_text())["merge_pairs"]
    assert (merged, wrong) == (pairs["predicted"], pairs["predicted"] - pairs["correct"])
