"""Upload throughput of the map server: fragments/s with 1, 4 and 16 concurrent clients.

Each fragment has 30 nodes with P+S+T+R (points, box + edges, caption, referrals), cut from
generated rooms (sgalign_server.data.synthetic) and placed in a random frame. For every
concurrency level a fresh server runs as its own process (`sgalign-server serve`, SQLite in a
temporary data dir, synchronous=FULL), so the clients' Python threads do not share its GIL.
Every upload carries a unique key and is acknowledged only after it is committed.

    .venv/bin/python benchmarks/bench_upload.py [--clients 1 4 16] [--uploads 200] [--model baseline]

Prints one table row per level and, with --json FILE, writes the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from sgalign_client.client import MapClient
from sgalign_client.fragment import Fragment
from sgalign_client.geometry import transform_fragment, yaw_transform


def make_fragments(n: int, nodes: int = 30, seed: int = 0) -> list[Fragment]:
    """``n`` distinct 30-node P+S+T+R fragments: a few generated rooms, each in many random frames."""
    from sgalign_server.data.synthetic import generate_scene

    rng = np.random.default_rng(seed)
    rooms = []
    s = seed
    while len(rooms) < 4:
        room = generate_scene(s, n_objects=(nodes + 5, nodes + 10)).with_modalities("PSTR")
        s += 1
        if len(room.nodes) >= nodes:
            keep = {n.id for n in room.nodes[:nodes]}
            room = room.replace(nodes=room.nodes[:nodes],
                                edges=tuple(e for e in room.edges if e.source in keep and e.target in keep))
            rooms.append(room)
    out = []
    for i in range(n):
        T = yaw_transform(float(rng.uniform(-np.pi, np.pi)), [*rng.uniform(-5, 5, 2), 0.0])
        out.append(transform_fragment(T, rooms[i % len(rooms)]).replace(map_id="bench", session=f"robot{i % 16}"))
    return out


def start_server(data_dir: Path, model: str, workers: int) -> tuple[subprocess.Popen, str]:
    cmd = [sys.executable, "-m", "sgalign_server.cli", "--log-level", "WARNING", "serve", "--data-dir", str(data_dir),
           "--port", "0", "--model", model, "--workers", str(workers)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = proc.stdout.readline()
    if not line.startswith("sgalign-server listening on"):
        proc.kill()
        raise RuntimeError(f"the server did not start: {line!r}")
    return proc, line.split()[-1]


def run_level(target: str, fragments: list[Fragment], clients: int, tag: str) -> dict:
    """Upload ``fragments`` split over ``clients`` threads (one channel each); wall time and latencies."""
    latencies: list[float] = []
    lock = threading.Lock()
    errors: list[BaseException] = []
    start_gate = threading.Barrier(clients + 1)

    def worker(c: int) -> None:
        mine = fragments[c::clients]
        with MapClient(target, timeout=60) as client:
            client.list_maps()  # connect before the clock starts
            start_gate.wait()
            for i, f in enumerate(mine):
                t = time.perf_counter()
                try:
                    client.upload(f, key=f"{tag}-{c}-{i}")
                except BaseException as e:  # noqa: BLE001 - counted and reported
                    errors.append(e)
                    continue
                with lock:
                    latencies.append(time.perf_counter() - t)

    threads = [threading.Thread(target=worker, args=(c,)) for c in range(clients)]
    for t in threads:
        t.start()
    start_gate.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    lat = np.array(latencies) * 1000
    return {"clients": clients, "uploads": len(latencies), "errors": len(errors), "seconds": round(wall, 3),
            "fragments_per_s": round(len(latencies) / wall, 2), "nodes_per_s": round(30 * len(latencies) / wall, 1),
            "p50_ms": round(float(np.percentile(lat, 50)), 2) if len(lat) else None,
            "p99_ms": round(float(np.percentile(lat, 99)), 2) if len(lat) else None}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--uploads", type=int, default=200, help="timed uploads per level (default %(default)s)")
    ap.add_argument("--warmup", type=int, default=10, help="untimed uploads first (default %(default)s)")
    ap.add_argument("--model", default="baseline", help="'baseline', a checkpoint path, or '' for the shipped model")
    ap.add_argument("--workers", type=int, default=16, help="server request threads (default %(default)s)")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = ap.parse_args(argv)

    fragments = make_fragments(args.uploads + args.warmup)
    size = len(__import__("sgalign_client.convert", fromlist=["_"]).fragment_to_proto(fragments[0]).SerializeToString())
    print(f"{len(fragments)} fragments of 30 nodes (P+S+T+R), {size / 1024:.0f} KiB each; model {args.model!r}; "
          f"{os.cpu_count()} CPUs", flush=True)
    results = []
    for clients in args.clients:
        with tempfile.TemporaryDirectory(prefix="sgalign-bench-") as tmp:
            proc, target = start_server(Path(tmp) / "data", args.model, args.workers)
            try:
                run_level(target, fragments[:args.warmup], 1, "warm")
                r = run_level(target, fragments[args.warmup:], clients, "run")
            finally:
                proc.terminate()
                proc.wait(timeout=60)
        results.append(r)
        print(f"clients {clients:>3}: {r['fragments_per_s']:>7.1f} fragments/s ({r['nodes_per_s']:.0f} nodes/s), "
              f"latency p50 {r['p50_ms']} ms p99 {r['p99_ms']} ms, {r['uploads']} uploads in {r['seconds']} s, "
              f"{r['errors']} errors", flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps({"model": args.model, "results": results}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
