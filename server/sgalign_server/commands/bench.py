"""``sgalign-server bench``: the benchmarks.

``bench encode`` runs here (the encoder's runtime and memory per node by modality set, from the
package alone). The service-level benchmarks (upload, index, merge, vector stores, load, fuzzing,
crash cycles) are scripts under ``benchmarks/`` of a source checkout; ``bench NAME [ARGS...]``
runs ``benchmarks/bench_NAME.py`` (or ``benchmarks/NAME.py``) with the same Python, passing what
follows ``--``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="run a benchmark (encode here; others from benchmarks/)",
                       description=__doc__.split("\n\n")[1])
    p.add_argument("name", help="encode, or a script of benchmarks/ (upload, index, merge, vector_stores, ...)")
    p.add_argument("--model", help="weights file (default: the shipped model)")
    p.add_argument("--runs", type=int, default=20, help="encode: timed calls per row (default %(default)s)")
    p.add_argument("--threads", type=int, default=2, help="encode: torch threads (default %(default)s)")
    p.add_argument("--points", type=int, default=512, help="encode: points per object (default %(default)s)")
    p.add_argument("--modalities", nargs="+", help="encode: modality sets, e.g. P P+M+S (default: all rows)")
    p.add_argument("--text-precision", choices=("fp32", "bf16"), default=None,
                   help="encode: text encoder precision (default: $SGALIGN_TEXT_PRECISION, else auto: bf16 "
                        "where the CPU has native bfloat16, fp32 elsewhere)")
    p.add_argument("--json", type=Path, help="encode: write the rows here")
    p.add_argument("args", nargs="*", help="arguments passed to a benchmarks/ script, after --, e.g. "
                                         "`sgalign-server bench upload -- --uploads 200`")
    p.set_defaults(func=run)


def cpu_description() -> str:
    """The CPU the figures come from: its model name, torch's vector capability (AVX2, AVX512, ...)
    and whether bfloat16 runs natively (what the text encoder's "auto" precision picks)."""
    import platform

    import torch

    from sgalign_server.model.text_encoder import native_bf16

    name = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            name = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), name)
    except OSError:
        pass
    return (f"{name}, {torch.backends.cpu.get_cpu_capability()}, "
            f"{'native' if native_bf16() else 'no native'} bfloat16, {os.cpu_count()} CPUs")


def _script(name: str) -> Path:
    root = Path(__file__).resolve().parents[3] / "benchmarks"
    for cand in (root / f"bench_{name}.py", root / f"{name}.py"):
        if cand.exists():
            return cand
    known = sorted(p.stem.removeprefix("bench_") for p in root.glob("*.py")) if root.exists() else []
    raise ValueError(f"bench: unknown benchmark {name!r}" + (f"; choose encode or one of {', '.join(known)}" if known
                     else " (the service benchmarks live in benchmarks/ of a source checkout)"))


def run(args: argparse.Namespace) -> int:
    if args.name != "encode":
        script = _script(args.name)
        return subprocess.call([sys.executable, str(script), *args.args], env=os.environ.copy())
    from rich.console import Console
    from rich.table import Table

    from sgalign_server.bench_encode import MODALITY_SETS, run_benchmark
    from sgalign_server.model.encoder import load_encoder

    enc = load_encoder(args.model)
    if args.text_precision:
        enc.text.precision = args.text_precision
    cpu = cpu_description()
    console = Console()
    console.print(f"encoder {enc.name} {enc.version}: 30-node fragment, {args.points} points per object, "
                  f"{args.threads} threads, text {enc.text.precision}, median of {args.runs}; CPU: {cpu}")
    rows = run_benchmark(enc, tuple(args.modalities or MODALITY_SETS), runs=args.runs, threads=args.threads,
                         points=args.points, progress=lambda r: console.print(
                             f"  {r.modalities:>10} {r.cache}: {r.median_ms:.1f} ms", highlight=False))
    table = Table(title="encode one fragment (ms, median)")
    for col in ("modalities", "caches", "total", "p90", "featurize", "network", "stored B/node", "input B/node"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(r.modalities, r.cache, f"{r.median_ms:.1f}", f"{r.p90_ms:.1f}", f"{r.featurize_ms:.1f}",
                      f"{r.network_ms:.1f}", f"{r.stored_bytes_per_node:,.0f}", f"{r.input_bytes_per_node:,.0f}")
    console.print(table)
    if args.json is not None:
        args.json.write_text(json.dumps({"model": {"name": enc.name, "version": enc.version}, "threads": args.threads,
                                         "points": args.points, "runs": args.runs,
                                         "text_precision": enc.text.precision, "cpu": cpu,
                                         "rows": [r.__dict__ for r in rows]}, indent=2) + "\n")
    return 0
