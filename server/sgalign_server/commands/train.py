"""``sgalign-server train``: train SGAligner++ (or, with --baseline, the SGAligner baseline)."""

from __future__ import annotations

import argparse
import dataclasses
import os
import shlex
import sys
from pathlib import Path

#: The data derivers iterate over sets of strings, whose order follows Python's per-process hash
#: seed: the same --seed would give other referrals (and other weights) in every run. Training
#: therefore always runs with a fixed hash seed (re-executing itself once when it is not set).
HASH_SEED = "0"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the SGAligner++ encoder and write a checkpoint",
                       description="Train on sub-scan pairs of synthetic scenes and the real training data; "
                                   "validation MRR (SGAligner convention) on held-out scans.")
    p.add_argument("--config", type=Path, help="training config (.toml or .json; fields of TrainConfig, [model] table)")
    p.add_argument("--data", type=Path, help="the shared data folder (default ../shared/data or $SGALIGN_DATA)")
    p.add_argument("--out", type=Path, required=True, help="where to write the weights (.pt)")
    p.add_argument("--resume", type=Path, help="a training state file (run dir/train_state.pt) to continue from")
    p.add_argument("--run-dir", type=Path, help="where the resumable training state goes "
                                               "(default ~/.cache/sgalign/runs/<out stem>)")
    p.add_argument("--seed", type=int, help="overrides the config's seed")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--epochs", type=int, help="overrides the config's epochs")
    p.add_argument("--init", type=Path, help="warm start from these weights (overrides the config's init_weights)")
    p.add_argument("--baseline", action="store_true", help="train the SGAligner baseline configuration")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (one line per epoch still)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if os.environ.get("PYTHONHASHSEED") != HASH_SEED:
        env = dict(os.environ, PYTHONHASHSEED=HASH_SEED)
        os.execve(sys.executable, [sys.executable, "-m", "sgalign_server.cli", *sys.argv[1:]], env)
    from sgalign_server.train import load_train_config, train

    cfg = load_train_config(args.config)
    changes: dict = {}
    if args.seed is not None:
        changes["seed"] = args.seed
    if args.epochs is not None:
        changes["epochs"] = args.epochs
    if args.init is not None:
        if not args.init.is_file():
            print(f"sgalign-server train: --init: no such file: {args.init}", file=sys.stderr)
            return 2
        changes["init_weights"] = str(args.init)
    if args.baseline:
        changes["model"] = dataclasses.replace(cfg.model, architecture="sgaligner", yaw_canonical=False)
    if changes:
        cfg = dataclasses.replace(cfg, **changes)
    command = f"PYTHONHASHSEED={HASH_SEED} sgalign-server " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    summary = train(cfg, args.out, data_root=args.data, resume=args.resume, device=args.device,
                    run_dir=args.run_dir, progress=not args.no_progress, command=command)
    for name, fig in summary["validation"].items():
        print(f"{name}: MRR {fig['mrr']:.4f}  Hits@1 {fig['hits@1']:.4f}  ({fig['anchors']} anchors, {fig['pairs']} pairs)")
    print(f"trained in {summary['train_seconds']:.0f} s (wall {summary['wall_seconds']:.0f} s); "
          f"wrote {summary['weights']} version {summary['version']}")
    return 0
