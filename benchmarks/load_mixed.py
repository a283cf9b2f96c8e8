"""Mixed load: concurrent clients mixing UploadFragment, MatchNodes, ScoreOverlap and
GetUnifiedGraph against `sgalign-server serve` (its own process) for a fixed time.

Each client draws its next call from a seeded mix (upload 30 %, match 30 %, overlap 25 %,
unified graph 15 %) over 4 maps seeded with a few fragments; queries use stored fragment ids or
inline (not stored) fragments. Every call has a deadline; any non-OK status is an error.

    .venv/bin/python benchmarks/load_mixed.py [--clients 16] [--seconds 60] [--db URL|postgres] [--json FILE]

Prints p50/p99 per RPC and the error count. The suite's short version is
tests/e2e/test_load_short.py.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import grpc
import numpy as np

from sgalign_client.client import MapClient
from sgalign_server.serve_process import ServeProcess
from sgalign_server.workload import synthetic_fragment

MAPS = ("load-0", "load-1", "load-2", "load-3")
MIX = (("UploadFragment", 0.30), ("MatchNodes", 0.30), ("ScoreOverlap", 0.25), ("GetUnifiedGraph", 0.15))


def run_load(target: str, clients: int, seconds: float, *, seed: int = 0, seed_fragments: int = 8,
             deadline_s: float = 30.0) -> dict:
    """Run the mix; returns {"calls": {rpc: n}, "p50_ms": {...}, "p99_ms": {...}, "errors": [...]}."""
    stored: list[tuple[str, str]] = []  # (fragment id, map id)
    lock = threading.Lock()
    with MapClient(target, timeout=deadline_s) as c:
        for i in range(seed_fragments):
            m = MAPS[i % len(MAPS)]
            stored.append((c.upload(synthetic_fragment(i, map_id=m, session="seed", key=f"seed-{i}")).fragment.fragment_id, m))
    latencies: dict[str, list[float]] = {name: [] for name, _ in MIX}
    errors: list[str] = []
    names, weights = [n for n, _ in MIX], np.array([w for _, w in MIX])
    stop_at = time.monotonic() + seconds

    def worker(k: int) -> None:
        rng = np.random.default_rng(seed * 1000 + k)
        n = 0
        with MapClient(target, timeout=deadline_s) as client:
            while time.monotonic() < stop_at:
                rpc = names[int(rng.choice(len(names), p=weights / weights.sum()))]
                m = MAPS[int(rng.integers(len(MAPS)))]
                with lock:
                    fid, fmap = stored[int(rng.integers(len(stored)))]
                inline = synthetic_fragment(int(rng.integers(1_000_000)), map_id=m, session=f"c{k}")
                start = time.perf_counter()
                try:
                    if rpc == "UploadFragment":
                        frag = synthetic_fragment(100_000 * (k + 1) + n, map_id=m, session=f"c{k}", key=f"c{k}-{n}")
                        reply = client.upload(frag)
                        with lock:
                            stored.append((reply.fragment.fragment_id, m))
                    elif rpc == "MatchNodes":
                        client.match(fid if rng.random() < 0.5 else inline, map_id=fmap, top_k=5)
                    elif rpc == "ScoreOverlap":
                        client.overlap(fid if rng.random() < 0.5 else inline, map_id=fmap)
                    else:
                        client.unified_graph(m)
                except grpc.RpcError as e:
                    with lock:
                        errors.append(f"{rpc}: {e.code().name}: {e.details()}")
                    continue
                finally:
                    n += 1
                with lock:
                    latencies[rpc].append(time.perf_counter() - start)

    threads = [threading.Thread(target=worker, args=(k,), daemon=True) for k in range(clients)]
    wall = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join(seconds + 2 * deadline_s)
    wall = time.perf_counter() - wall
    pct = {q: {r: round(float(np.percentile(v, q)) * 1000, 1) if v else None for r, v in latencies.items()}
           for q in (50, 99)}
    return {"clients": clients, "seconds": round(wall, 1), "calls": {r: len(v) for r, v in latencies.items()},
            "p50_ms": pct[50], "p99_ms": pct[99], "errors": errors, "stored_fragments": len(stored)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=60)
    ap.add_argument("--workers", type=int, default=16)
    ap.add_argument("--db", default="", help="a database URL, 'postgres' for a temporary local database, or empty for SQLite")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="sgalign-load-") as tmp, contextlib.ExitStack() as stack:
        db = args.db
        if db == "postgres":
            from sgalign_server.store.testing import temporary_postgres_database

            db = stack.enter_context(temporary_postgres_database(prefix="sgalign_load"))
        with ServeProcess(Path(tmp) / "data", db, workers=args.workers) as server:
            result = run_load(server.target, args.clients, args.seconds)
    result["backend"] = "postgresql" if db else "sqlite"
    print(f"{'rpc':<16} {'calls':>6} {'p50 ms':>8} {'p99 ms':>8}")
    for rpc, n in result["calls"].items():
        print(f"{rpc:<16} {n:>6} {result['p50_ms'][rpc]!s:>8} {result['p99_ms'][rpc]!s:>8}")
    print(f"errors: {len(result['errors'])} {result['errors'][:5]}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0 if not result["errors"] else 1


if __name__ == "__main__":
    sys.exit(main())
