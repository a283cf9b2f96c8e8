"""``sgalign-server calibrate``: choose a model's overlap threshold on held-out validation scans.

The threshold on the alignment score that maximises the F1 of the server's overlap verdict
(alignment score >= threshold AND geometric verification) on validation pairs of the ScanNet
layouts (scene numbers ending in 7; never the test split) is written into the checkpoint's meta (the weights and the model version are unchanged) and into the summary JSON
beside it. The server and ``evaluate`` use it by default.
"""

from __future__ import annotations

import argparse
import json
import shlex
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="choose a model's overlap threshold on validation scans",
                       description=__doc__.split("\n\n")[1])
    p.add_argument("--model", type=Path, required=True, help="the weights file to calibrate (rewritten in place)")
    p.add_argument("--pairs", type=int, default=120, help="validation pairs (as many negatives follow) (default %(default)s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", type=Path, help="the layouts folder (default: under ../shared/data or $SGALIGN_DATA)")
    p.add_argument("--dry-run", action="store_true", help="print the threshold, write nothing")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sgalign_server.evaluate import EvalOptions, run_evaluation
    from sgalign_server.model.checkpoint import update_meta

    if not args.model.exists():
        raise FileNotFoundError(f"--model: {args.model} does not exist")
    command = shlex.join(["sgalign-server", "calibrate", "--model", str(args.model), "--pairs", str(args.pairs),
                          "--seed", str(args.seed)] + (["--data", str(args.data)] if args.data else []))
    opts = EvalOptions(dataset="scannet-layouts", data=args.data, n_pairs=args.pairs, seed=args.seed,
                       model=str(args.model), threshold=0.5, split="validation")
    result = run_evaluation(opts)
    ov, vo = result["overlap"], result["overlap_verified"]
    # The server's verdict is "alignment score >= threshold AND geometric verification": the
    # threshold is the one that maximises that verdict's F1 (the score-only optimum is reported too).
    threshold = round(float(vo["best_threshold_here"]), 4)
    calibration = {"dataset": "scannet-layouts", "split": "validation", "pairs": args.pairs, "seed": args.seed,
                   "verified_f1": round(float(vo["best_f1_here"]), 4), "auc": ov["auc"],
                   "score_only_threshold": round(float(ov["best_threshold_here"]), 4),
                   "score_only_f1": round(float(ov["best_f1_here"]), 4), "command": command}
    print(f"overlap threshold {threshold} (validation: verified F1 {calibration['verified_f1']:.4f}; score only: best "
          f"F1 {calibration['score_only_f1']:.4f} at {calibration['score_only_threshold']}; AUC {ov['auc']:.4f})")
    if args.dry_run:
        return 0
    update_meta(args.model, {"overlap_threshold": threshold, "calibration": calibration})
    summary = args.model.with_suffix(".json")
    if summary.exists():
        data = json.loads(summary.read_text())
        data["overlap_threshold"], data["calibration"] = threshold, calibration
        summary.write_text(json.dumps(data, indent=2, sort_keys=True))
    print(f"wrote the threshold into {args.model}" + (f" and {summary}" if summary.exists() else ""))
    return 0
