"""How much an ``evaluate`` figure moves with the seed: one ``sgalign-server evaluate`` per seed,
then each headline figure per seed and its median, mean, minimum and maximum.

A figure measured on one seed is one draw: the seed picks the pairs or scenarios, their cuts and
frames, and the registration's sampling. The recorded figures keep their stated seed (0); this
says how far from them another seed lands, so a figure a few pairs from its goal can be read for
what it is. Every figure comes from the real ``sgalign-server evaluate`` (one process per seed,
``OMP_NUM_THREADS=1``, ``--jobs`` at a time); nothing is chosen by it.

    SGALIGN_DATA=../shared/data .venv/bin/python scripts/seed_spread.py --seeds 0 1 2 3 4 [--jobs 2]
        [--json FILE] -- --task merge --dataset scannet-layouts --split test --pairs 200 --model shipped

Everything after ``--`` goes to ``sgalign-server evaluate`` as it is (no ``--seed`` or ``--json``:
this script adds them).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Sequence

#: The headline figures read off evaluate's JSON (dotted paths), in the order printed; a run that
#: lacks one (another task) leaves it out.
FIGURES = (
    "mrr", "hits@1", "overlap_verified.f1", "overlap_verified_evidence_rules.f1", "registration.success_rate",
    "merge_precision", "merge_recall", "posed_share", "median_pose_translation_m",
    "mixed_map.false_merges_across_scans",
)


def figure(result: dict, path: str) -> float | None:
    """The number at dotted ``path`` of an evaluate result, None when absent or not a number."""
    node: object = result
    for part in path.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return float(node) if isinstance(node, (int, float)) and not isinstance(node, bool) else None


def spread(results: dict[int, dict], figures: Sequence[str] = FIGURES) -> dict[str, dict]:
    """Per figure: its value per seed and the median, mean, min and max over the seeds that have it."""
    out = {}
    for name in figures:
        values = {seed: v for seed, r in sorted(results.items()) if (v := figure(r, name)) is not None}
        if not values:
            continue
        xs = list(values.values())
        out[name] = {"per_seed": values, "median": statistics.median(xs), "mean": statistics.fmean(xs),
                     "min": min(xs), "max": max(xs)}
    return out


def run_seed(evaluate_args: Sequence[str], seed: int, workdir: Path) -> dict:
    """One ``sgalign-server evaluate ... --seed seed``; its JSON result."""
    out = workdir / f"seed{seed}.json"
    cmd = [sys.executable, "-m", "sgalign_server.cli", "evaluate", *evaluate_args, "--seed", str(seed), "--json", str(out)]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONHASHSEED": "0"}
    done = subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if done.returncode != 0:
        tail = "\n".join(done.stderr.strip().splitlines()[-5:])
        raise RuntimeError(f"seed {seed}: sgalign-server evaluate exited with {done.returncode}:\n{tail}")
    return json.loads(out.read_text())


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv:
        raise SystemExit("give evaluate's arguments after '--', e.g. -- --task merge --dataset scannet-layouts ...")
    cut = argv.index("--")
    own, evaluate_args = argv[:cut], argv[cut + 1:]
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--jobs", type=int, default=2, help="evaluate processes at a time (one thread each)")
    ap.add_argument("--json", type=Path, help="write the per-seed results' figures and their spread here")
    args = ap.parse_args(own)
    for flag in ("--seed", "--json"):
        if flag in evaluate_args:
            raise SystemExit(f"{flag} is set per seed by this script; leave it out of evaluate's arguments")
    if len(set(args.seeds)) != len(args.seeds):
        raise SystemExit("--seeds: each seed once")
    if args.jobs < 1:
        raise SystemExit("--jobs: at least 1")
    with tempfile.TemporaryDirectory(prefix="sgalign-seeds-") as tmp, ThreadPoolExecutor(args.jobs) as pool:
        futures = {seed: pool.submit(run_seed, evaluate_args, seed, Path(tmp)) for seed in args.seeds}
        try:
            results = {seed: f.result() for seed, f in futures.items()}
        except RuntimeError as err:
            raise SystemExit(str(err)) from None
    table = spread(results)
    command = "sgalign-server evaluate " + " ".join(evaluate_args) + " --seed S"
    print(f"{command}, seeds {' '.join(map(str, args.seeds))}")
    print(f"{'figure':<38}" + "".join(f"{'seed ' + str(s):>10}" for s in args.seeds)
          + "".join(f"{h:>10}" for h in ("median", "mean", "min", "max")))
    for name, row in table.items():
        cells = "".join(f"{row['per_seed'][s]:>10.4f}" if s in row["per_seed"] else f"{'-':>10}" for s in args.seeds)
        print(f"{name:<38}{cells}" + "".join(f"{row[k]:>10.4f}" for k in ("median", "mean", "min", "max")))
    if args.json:
        args.json.write_text(json.dumps({"command": command, "seeds": args.seeds, "figures": table}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
