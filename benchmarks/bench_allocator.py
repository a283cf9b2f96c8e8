"""What glibc's allocator costs the encoder: page faults, system and user CPU, wall time per encode,
with ``process_tuning.keep_freed_memory`` (the default of every sgalign-server process) and without
(``SGALIGN_MALLOC_TUNING=0``: glibc's defaults).

Each measurement is a fresh interpreter encoding the encode benchmark's 30-node fragment
(``bench_encode.benchmark_fragment``, the chosen modalities, mesh cache cleared before every call)
``--calls`` times after a warm-up; the two settings alternate for ``--rounds`` rounds so that
both see the same machine.

    .venv/bin/python benchmarks/bench_allocator.py [--modalities P+M+S] [--calls 40] [--rounds 3] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

CHILD = r"""
import json, resource, statistics, sys, time
from sgalign_server.process_tuning import keep_freed_memory
tuned = keep_freed_memory()
import torch
torch.set_num_threads(int(sys.argv[3]))
from sgalign_server.bench_encode import benchmark_fragment, restrict
from sgalign_server.model.encoder import load_encoder
enc = load_encoder()
frag = restrict(benchmark_fragment(), sys.argv[1])
def call():
    if enc.mesh_cache is not None:
        enc.mesh_cache.clear()
    t = time.perf_counter()
    enc.encode(frag)
    return time.perf_counter() - t
for _ in range(5):
    call()
r0 = resource.getrusage(resource.RUSAGE_SELF)
walls = [call() for _ in range(int(sys.argv[2]))]
r1 = resource.getrusage(resource.RUSAGE_SELF)
n = len(walls)
print(json.dumps({"tuned": tuned, "wall_ms": 1000 * statistics.median(walls),
                  "minor_faults": (r1.ru_minflt - r0.ru_minflt) / n,
                  "user_ms": 1000 * (r1.ru_utime - r0.ru_utime) / n, "sys_ms": 1000 * (r1.ru_stime - r0.ru_stime) / n}))
"""


def measure(tuning: bool, modalities: str, calls: int, threads: int) -> dict:
    env = {**os.environ, "SGALIGN_MALLOC_TUNING": "1" if tuning else "0"}
    out = subprocess.run([sys.executable, "-c", CHILD, modalities, str(calls), str(threads)], env=env,
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--modalities", default="P+M+S")
    ap.add_argument("--calls", type=int, default=40)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default="")
    args = ap.parse_args(argv)
    runs: dict[str, list[dict]] = {"glibc defaults": [], "keep_freed_memory": []}
    for r in range(args.rounds):
        for name, tuning in (("glibc defaults", False), ("keep_freed_memory", True)):
            m = measure(tuning, args.modalities, args.calls, args.threads)
            if m["tuned"] != tuning:
                raise SystemExit(f"round {r}: keep_freed_memory() returned {m['tuned']} with tuning={tuning}")
            runs[name].append(m)
            print(f"round {r + 1} {name:<18} wall {m['wall_ms']:6.2f} ms  faults {m['minor_faults']:7.0f}  "
                  f"user {m['user_ms']:6.2f} ms  sys {m['sys_ms']:5.2f} ms per call", flush=True)
    print(f"{args.modalities}, {args.calls} calls x {args.rounds} rounds, {args.threads} torch threads; medians of the rounds:")
    summary = {}
    for name, ms in runs.items():
        summary[name] = {k: round(statistics.median(m[k] for m in ms), 2) for k in ("wall_ms", "minor_faults", "user_ms", "sys_ms")}
        s = summary[name]
        print(f"  {name:<18} wall {s['wall_ms']:6.2f} ms  faults {s['minor_faults']:7.0f}  user {s['user_ms']:6.2f} ms  "
              f"sys {s['sys_ms']:5.2f} ms")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "runs": runs, "summary": summary}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
