"""``sgalign-server fit-verdict``: fit the learned merge verdict of an encoder checkpoint.

Examples from merge scenarios of ScanNet layouts train scans and synthetic rooms; the threshold
chosen on ScanNet layouts validation scenarios (see sgalign_server.fit_verdict). The verdict is
written into the checkpoint's meta (key merge_verdict; the weights and the model version are
unchanged) and into the summary JSON beside it; the server and ``evaluate --task merge`` use it by
default for that model.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fit-verdict", help="fit an encoder's learned merge verdict (merge scenarios of train scans)",
                       description=__doc__.split("\n\n")[1])
    p.add_argument("--model", type=Path, required=True, help="the weights file (its meta is rewritten in place)")
    p.add_argument("--scenarios", type=int, default=400,
                   help="ScanNet layouts train-scan scenarios (default %(default)s)")
    p.add_argument("--synthetic", type=int, default=200, help="synthetic scenarios (default %(default)s)")
    p.add_argument("--pointcloud", type=int, default=0,
                   help="synthetic scenarios with point clouds only (no boxes, meshes or text), so that the "
                        "verdict also sees pairs of objects without boxes (default %(default)s)")
    p.add_argument("--validation", type=int, default=50,
                   help="ScanNet layouts validation scenarios for the threshold, per validation seed "
                        "(default %(default)s)")
    p.add_argument("--validation-seeds", type=int, nargs="+", default=[0], metavar="SEED",
                   help="scenario seeds of the validation scenarios: the threshold must keep --min-precision over "
                        "all of them together and no false merge in any seed's mixed map (default: 0)")
    p.add_argument("--thresholds", type=float, nargs="+", metavar="T",
                   help="the thresholds to choose from (default: sgalign_server.fit_verdict.THRESHOLDS, 0.05 to 0.6)")
    p.add_argument("--threshold-only", action="store_true",
                   help="keep the verdict the checkpoint holds (fitted for its version) and choose its threshold "
                        "again on the validation scenarios; collects no examples, so --scenarios, --synthetic, "
                        "--pointcloud, --seed, --label, --kind and --min-verified do not apply")
    p.add_argument("--data", type=Path,
                   help="the ScanNet layouts folder (default: under ../shared/data or $SGALIGN_DATA)")
    p.add_argument("--seed", type=int, default=11, help="scenario seed of the examples (default %(default)s; "
                                                        "evaluate's scenarios use seed 0)")
    p.add_argument("--min-precision", type=float, default=0.99,
                   help="merge precision the threshold must keep on validation (default %(default)s; 0.98 until "
                        "session 25, where it let false merges into validation maps: docs/RESULTS.md, 0x)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="processes collecting examples, and running the validation seeds (default %(default)s)")
    p.add_argument("--min-verified", type=int, default=2,
                   help="verified matches a pair the verdict links needs (default %(default)s)")
    p.add_argument("--label", choices=("transform", "links"), default="links",
                   help="what makes an example right: 'transform' (RMSE < 0.2 m) or 'links' (that, or the merge's "
                        "node links under it right; see fit_verdict.LABELS) (default %(default)s)")
    p.add_argument("--kind", choices=("trees", "logistic"), default="trees",
                   help="the verdict's model: 'trees' (gradient-boosted trees, matching.verdict.TreeVerdict) or "
                        "'logistic' (logistic regression, the verdict before session 21) (default %(default)s)")
    p.add_argument("--dry-run", action="store_true", help="print the verdict, write nothing")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sgalign_server.commands.train import HASH_SEED

    if os.environ.get("PYTHONHASHSEED") != HASH_SEED:  # the derived referrals follow the hash seed (train.py)
        env = dict(os.environ, PYTHONHASHSEED=HASH_SEED)
        os.execve(sys.executable, [sys.executable, "-m", "sgalign_server.cli", *sys.argv[1:]], env)
    from sgalign_server import evaluate as E
    from sgalign_server import fit_verdict as F
    from sgalign_server.matching.verdict import choose_l2, cross_validated_log_loss, fit_tree_verdict, fit_verdict

    if not args.model.exists():
        raise FileNotFoundError(f"--model: {args.model} does not exist")
    for name in ("scenarios", "synthetic", "pointcloud", "validation", "workers"):
        if getattr(args, name) < (1 if name in ("validation", "workers") else 0):
            raise ValueError(f"--{name}: must be positive, got {getattr(args, name)}")
    if args.min_verified < 1:
        raise ValueError(f"--min-verified: must be >= 1, got {args.min_verified}")
    if not 0.0 < args.min_precision <= 1.0:
        raise ValueError(f"--min-precision: must lie in (0, 1], got {args.min_precision}")
    if len(set(args.validation_seeds)) != len(args.validation_seeds):
        raise ValueError(f"--validation-seeds: repeated seeds in {args.validation_seeds}")
    seeds = list(args.validation_seeds)
    thresholds = tuple(sorted(set(args.thresholds))) if args.thresholds else F.THRESHOLDS
    if not all(0.0 <= t <= 1.0 for t in thresholds):
        raise ValueError(f"--thresholds: each must lie in [0, 1], got {args.thresholds}")
    chosen_on = (f"--validation {args.validation}" + (f" --validation-seeds {' '.join(map(str, seeds))}" if seeds != [0] else "")
                 + (f" --thresholds {' '.join(f'{t:g}' for t in thresholds)}" if args.thresholds else "")
                 + f" --min-precision {args.min_precision}")
    data = f" --data {shlex.quote(str(args.data))}" if args.data else ""
    head = f"PYTHONHASHSEED={HASH_SEED} sgalign-server fit-verdict --model {shlex.quote(str(args.model))}"
    t0 = time.perf_counter()
    encoder = E.load_matcher(str(args.model))
    progress = lambda m: print(m, flush=True)  # noqa: E731
    if args.threshold_only:
        from sgalign_server.encoding import merge_verdict

        model = merge_verdict(encoder)
        if model is None:
            raise ValueError(f"--threshold-only: {args.model} holds no merge verdict fitted for its version "
                             f"{encoder.version}; run fit-verdict without --threshold-only first")
        print(f"choosing the threshold of the checkpoint's verdict again on {args.validation} validation scenarios "
              f"of seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))}", flush=True)
        table = F.threshold_table(model, seeds, args.validation, encoder, args.data, thresholds, workers=args.workers,
                                  model_ref=str(args.model), progress=progress)
        threshold = F.choose_threshold(table, args.min_precision)
        record = {**encoder.meta["merge_verdict"], **model.with_threshold(threshold).to_dict(), "validation": table,
                  "threshold_command": f"{head} --threshold-only {chosen_on}{data}",
                  "threshold_seconds": round(time.perf_counter() - t0, 1)}
        return _write(args, record, threshold, t0)
    command = (f"{head} --scenarios {args.scenarios} --synthetic {args.synthetic} {chosen_on} "
               f"--seed {args.seed} --min-verified {args.min_verified} "
               f"--label {args.label} --kind {args.kind}" + (f" --pointcloud {args.pointcloud}" if args.pointcloud else "")
               + data)
    sources = [(d, s, n, m) for d, s, n, m in (("scannet-layouts", "train", args.scenarios, None),
                                               ("synthetic", "all", args.synthetic, None),
                                               ("synthetic", "all", args.pointcloud, "P")) if n]
    if not sources:
        raise ValueError("--scenarios, --synthetic and --pointcloud are all 0: no examples")
    named = ", ".join(f"{n} {d}{' ' + m + '-only' if m else ''} scenarios" for d, _, n, m in sources)
    print(f"collecting examples ({named}, seed {args.seed}, {args.workers} worker(s))", flush=True)
    ex = F.collect(sources, args.seed, str(args.model), args.workers, progress=progress, data=args.data,
                   label=args.label)
    l2, losses = choose_l2(ex.X, ex.y, ex.groups)
    held_out = {"logistic": losses[l2]}
    if args.kind == "trees":
        held_out["trees"] = cross_validated_log_loss(fit_tree_verdict, ex.X, ex.y, ex.groups)
        model = fit_tree_verdict(ex.X, ex.y, model_version=encoder.version, min_verified=args.min_verified)
    else:
        model = fit_verdict(ex.X, ex.y, l2=l2, model_version=encoder.version, min_verified=args.min_verified)
    print(f"fitted {'boosted trees' if args.kind == 'trees' else 'a logistic regression'} on {len(ex.y)} registered "
          f"pairs ({int(ex.y.sum())} right by '{args.label}'); held-out log loss by 5-fold cross-validation over "
          f"scenarios: logistic {held_out['logistic']:.4f} (L2 weight {l2:g}; "
          f"{', '.join(f'{k:g}: {v:.4f}' for k, v in losses.items())})"
          + (f", trees {held_out['trees']:.4f}" if "trees" in held_out else "")
          + f"; choosing the threshold on {args.validation} validation scenarios of seed{'s' if len(seeds) > 1 else ''} "
          + ", ".join(map(str, seeds)), flush=True)
    table = F.threshold_table(model, seeds, args.validation, encoder, args.data, thresholds, workers=args.workers,
                              model_ref=str(args.model), progress=progress)
    threshold = F.choose_threshold(table, args.min_precision)
    model = model.with_threshold(threshold)
    counts = {" / ".join(k) if isinstance(k, tuple) else k: v for k, v in sorted(ex.counts.items(), key=str)}
    record = {**model.to_dict(), "examples": counts, "l2": l2,
              "cross_validation_log_loss": {str(k): v for k, v in losses.items()}, "held_out_log_loss": held_out,
              "validation": table,
              "command": command, "seconds": round(time.perf_counter() - t0, 1)}
    return _write(args, record, threshold, t0)


def _write(args: argparse.Namespace, record: dict, threshold: float, t0: float) -> int:
    """Print the chosen threshold, then write ``record`` into the checkpoint's meta and its summary JSON."""
    from sgalign_server.model.checkpoint import update_meta

    print(f"threshold {threshold} ({time.perf_counter() - t0:.0f} s)")
    if args.dry_run:
        print(json.dumps(record, indent=2))
        return 0
    update_meta(args.model, {"merge_verdict": record})
    summary = args.model.with_suffix(".json")
    if summary.exists():
        data = json.loads(summary.read_text())
        # the summary is for reading: the trees' node arrays (a few hundred kB) stay in the checkpoint
        data["merge_verdict"] = {k: v for k, v in record.items() if k != "trees"} | (
            {"trees": f"{len(record['trees'])} trees, in the checkpoint's meta"} if "trees" in record else {})
        summary.write_text(json.dumps(data, indent=2, sort_keys=True))
    print(f"wrote the merge verdict into {args.model}" + (f" and {summary}" if summary.exists() else ""))
    return 0
