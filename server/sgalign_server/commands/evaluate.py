"""``sgalign-server evaluate``: the alignment benchmark (prints a table, writes JSON)."""

from __future__ import annotations

import argparse
import json
import shlex
from pathlib import Path

DATASETS = ("synthetic", "scannet-layouts", "scannet-points", "3rscan-pair", "pairs")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="benchmark node matching, the overlap check and registration",
                       description="Benchmark a matcher on source/reference pairs (see docs/method.md).")
    p.add_argument("--dataset", required=True, choices=DATASETS)
    p.add_argument("--data", type=Path, help="dataset input: a folder (layouts, npz scans, pairs) or A.npy "
                                            "(default: under ../shared/data or $SGALIGN_DATA)")
    p.add_argument("--ref-data", type=Path, help="scannet-layouts: folder of predicted layouts "
                                                "(predicted-vs-ground-truth mode); 3rscan-pair: B.npy")
    p.add_argument("--layouts", type=Path, help="scannet-points: folder of layout JSONs to join by object id")
    p.add_argument("--text", type=Path, action="append", default=[],
                   help="scannet-points: ScanRefer JSON and/or Nr3D CSV (repeat the flag for both)")
    p.add_argument("--pairs", type=int, default=100, help="positive pairs (as many negatives follow) "
                                                          "(default %(default)s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--transform", choices=("random", "identity", "so3"), default="random",
                   help="random: yaw in [0, 2pi) + translation in [-2, 2] m (default); so3: any rotation")
    p.add_argument("--modalities", help="source modalities, e.g. P,M,S,T,R (default: the dataset's best)")
    p.add_argument("--ref-modalities", help="reference modalities (default: as --modalities)")
    p.add_argument("--model", help="'shipped' (the SGAligner++ weights in the package; the default), 'baseline' (non-learned), or a weights file")
    p.add_argument("--split", default="validation", choices=("train", "validation", "test", "all"),
                   help="scannet-layouts: which scans of the folder (default %(default)s, held out)")
    p.add_argument("--threshold", type=float, default=None,
                   help="alignment-score threshold for overlap (default: the model's calibrated one, see "
                        "`sgalign-server calibrate`; 0.5 for models without one)")
    p.add_argument("--points", type=int, default=None,
                   help="points per object cloud (P) fed to the PointNet after farthest point sampling "
                        "(default: the model's, 512)")
    p.add_argument("--task", default="match", choices=("match", "merge"),
                   help="match: source/reference pairs; merge: multi-robot scenarios of 3-5 fragments per scan "
                        "(--pairs = scenarios)")
    p.add_argument("--merge-verdict", default="model", choices=("model", "evidence"),
                   help="merge task: the model's learned merge verdict (`sgalign-server fit-verdict`; the "
                        "evidence rules for a model without one) or the evidence rules (default %(default)s)")
    p.add_argument("--json", type=Path, help="write the results here")
    p.set_defaults(func=run)


def _command_line(args: argparse.Namespace) -> str:
    parts = ["sgalign-server", "evaluate", "--dataset", args.dataset]
    for flag in ("data", "ref_data", "layouts", "modalities", "ref_modalities", "model", "json"):
        value = getattr(args, flag)
        if value is not None:
            parts += [f"--{flag.replace('_', '-')}", str(value)]
    for t in args.text:
        parts += ["--text", str(t)]
    parts += ["--pairs", str(args.pairs), "--seed", str(args.seed), "--transform", args.transform,
              "--split", args.split, "--task", args.task]
    if args.threshold is not None:
        parts += ["--threshold", str(args.threshold)]
    if args.points is not None:
        parts += ["--points", str(args.points)]
    if args.task == "merge":
        parts += ["--merge-verdict", args.merge_verdict]
    return shlex.join(parts)


def _fmt(x: object, digits: int = 4) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, float):
        return f"{x:.{digits}f}"
    return str(x)


def print_table(result: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    mods = result["modalities"]
    table = Table(title=f"evaluate {result['dataset']}: {result['model']['name']} {result['model']['version']}, "
                        f"{result['positive_pairs']}+{result['negative_pairs']} pairs, seed {result['seed']}")
    table.add_column("metric")
    table.add_column("value", justify="right")
    rows = [
        ("modalities src / ref", f"{mods['source']} / {mods['reference']}"),
        ("given / derived", f"{mods['given'] or '-'} / {mods['derived'] or '-'}"),
        ("anchors", result["anchors"]),
        ("MRR (SGAligner)", result["mrr"]), ("Hits@1", result["hits@1"]), ("Hits@3", result["hits@3"]),
        ("Hits@5", result["hits@5"]), ("MRR (SG-PGM)", result["pgm_mrr"]), ("Hits@1 (SG-PGM)", result["pgm_hits@1"]),
    ]
    ov = result["overlap"]
    rows += [(f"overlap P/R/F1 @ {ov['threshold']}", f"{_fmt(ov['precision'], 3)} / {_fmt(ov['recall'], 3)} / "
                                                     f"{_fmt(ov['f1'], 3)}"), ("overlap AUC", ov["auc"])]
    vo = result.get("overlap_verified")
    if vo:
        rows.append(("overlap verified P/R/F1 (score + geometry)",
                     f"{_fmt(vo['precision'], 3)} / {_fmt(vo['recall'], 3)} / {_fmt(vo['f1'], 3)}"))
    reg = result["registration"]
    if reg is None:
        rows.append(("registration", "n/a"))
    else:
        rows += [("registration success (RMSE < 0.2 m)", reg["success_rate"]),
                 ("median RRE (deg) / RTE (m)", f"{_fmt(reg['median_rre_deg'], 2)} / {_fmt(reg['median_rte_m'], 3)}")]
    rows += [("encode ms / fragment", _fmt(result["encode_ms_per_fragment"], 2)),
             ("total seconds", _fmt(result["seconds"]["total"], 1))]
    for k, v in rows:
        table.add_row(k, _fmt(v))
    Console().print(table)


def print_merge_table(result: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"evaluate --task merge {result['dataset']}: {result['model']['name']} "
                        f"{result['model']['version']}, {result['scenarios']} scenarios, seed {result['seed']}")
    table.add_column("metric")
    table.add_column("value", justify="right")
    mixed = result["mixed_map"]
    rows = [("modalities", result["modalities"]), ("merge verdict", result.get("merge_verdict", "-")),
            ("fragments", result["fragments"]),
            ("merge precision / recall", f"{_fmt(result['merge_precision'], 3)} / {_fmt(result['merge_recall'], 3)}"),
            ("recall linking the pairs of >= 3 shared objects",
             _fmt(result["reachable_recall"]["shared"], 3) if "reachable_recall" in result else "-"),
            ("... one of which keeps a box face in both",
             _fmt(result["reachable_recall"]["face_kept"], 3) if "reachable_recall" in result else "-"),
            ("fragments posed in the map frame", result["posed_share"]),
            ("median pose error (deg / m)", f"{_fmt(result['median_pose_rotation_deg'], 2)} / "
                                            f"{_fmt(result['median_pose_translation_m'], 3)}"),
            ("poses within 0.1 m and 2 deg", result["pose_success_0.1m_2deg"]),
            (f"mixed map ({mixed['scans']} places): false merges", mixed["false_merges_across_scans"]),
            ("mixed map precision / recall", f"{_fmt(mixed['merge_precision'], 3)} / {_fmt(mixed['merge_recall'], 3)}"),
            ("add ms / fragment", _fmt(result["add_ms_per_fragment"], 1)), ("total seconds", _fmt(result["seconds"], 1))]
    for k, v in rows:
        table.add_row(k, _fmt(v))
    Console().print(table)


def run(args: argparse.Namespace) -> int:
    from sgalign_server.evaluate import EvalOptions, run_evaluation

    opts = EvalOptions(dataset=args.dataset, data=args.data, ref_data=args.ref_data, layouts=args.layouts,
                       text=tuple(args.text), n_pairs=args.pairs, seed=args.seed, transform=args.transform,
                       modalities=args.modalities, ref_modalities=args.ref_modalities, model=args.model,
                       threshold=args.threshold, split=args.split, task=args.task,
                       points=args.points, merge_verdict=args.merge_verdict)
    result = run_evaluation(opts, command=_command_line(args))
    (print_merge_table if args.task == "merge" else print_table)(result)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
