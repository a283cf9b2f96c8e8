"""Speed of the data pipeline: synthetic scene generation and the sub-scan pair protocol.

    .venv/bin/python benchmarks/bench_data.py [--scenes 200] [--pairs 200] [--workers 2]

Prints CPU-independent wall-clock figures (seconds, scenes/s, pairs/s). The layout figures need
the shared ScanNet layouts (../shared/data/scannet-layouts/train, or $SGALIGN_DATA); they are
skipped when absent.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from sgalign_client.io.scannet import load_scannet_layout
from sgalign_server.data.predicted import make_predicted_pairs, write_perturbed_layouts
from sgalign_server.data.protocol import make_pairs
from sgalign_server.data.synthetic import generate_scenes

DATA = Path(os.environ.get("SGALIGN_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def timed(label: str, fn, count: int, unit: str):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    print(f"{label:<58} {wall:7.2f} s wall {cpu:7.2f} s cpu  {count / wall:8.1f} {unit}/s")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=200)
    ap.add_argument("--pairs", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    n = args.scenes
    scenes = timed(f"generate_scenes({n}), 1 process", lambda: generate_scenes(n, seed=0), n, "scenes")
    if args.workers > 1:
        timed(f"generate_scenes({n}), {args.workers} processes", lambda: generate_scenes(n, seed=0, workers=args.workers), n, "scenes")
    k = args.pairs
    timed(f"make_pairs(synthetic, {k}) -> {2 * k} pairs", lambda: make_pairs(scenes, k, seed=0), 2 * k, "pairs")
    folder = DATA / "scannet-layouts" / "train"
    if not folder.is_dir():
        print(f"(layout figures skipped: {folder} is absent)")
        return
    files = sorted(folder.glob("*.json"))
    layouts = timed(f"load_scannet_layout x {len(files)}", lambda: [load_scannet_layout(p) for p in files], len(files), "files")
    timed(f"make_pairs(layouts, {k}) -> {2 * k} pairs", lambda: make_pairs(layouts, k, seed=0), 2 * k, "pairs")
    timed(f"make_pairs(layouts, {k}, derive='SRT') -> {2 * k} pairs", lambda: make_pairs(layouts, k, seed=0, derive="SRT"), 2 * k, "pairs")
    with tempfile.TemporaryDirectory() as tmp:
        sub = files[:100]
        src = Path(tmp) / "gt"
        src.mkdir()
        for p in sub:
            (src / p.name).symlink_to(p)
        written = write_perturbed_layouts(src, Path(tmp) / "pred", seed=0)
        preds = [load_scannet_layout(p) for p in written]
        gts = [layouts[files.index(p)] for p in sub]
        timed(f"make_predicted_pairs(100 scans, {k}) -> {2 * k} pairs", lambda: make_predicted_pairs(gts, preds, k, seed=0), 2 * k, "pairs")


if __name__ == "__main__":
    main()
