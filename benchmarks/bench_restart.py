"""First uploads after a restart: a map of N stored fragments, the server stopped and started again.

A map's merge state is rebuilt from the store after a start (map_merge.py); ``serve`` does it in
the background right after it starts listening (``--warm-merge 1``, the default) and warms the
encoder up, or, with ``--warm-merge 0``, on the map's first use. This measures what a robot sees:
``sgalign-server serve`` as its own process (SQLite in a temporary data dir, the bench's encoder
and merge children), N of the upload benchmark's 30-node P+S+T+R fragments uploaded from 8
clients, a graceful stop, a new start on the same data, a wait, then three uploads into that map
and one into a new map, one client.

    .venv/bin/python benchmarks/bench_restart.py [--fragments 100] [--wait 15] [--warm-merge 0|1]
        [--model ''] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_upload import make_fragments, run_level, start_server  # noqa: E402

from sgalign_client.client import MapClient  # noqa: E402


def start(data_dir: Path, model: str, warm_merge: int) -> tuple[subprocess.Popen, str, float]:
    """The server as the upload benchmark starts it (serve's default children), and the seconds
    until it listened."""
    from sgalign_server.service.child import children_default

    t0 = time.perf_counter()
    proc, target = start_server(data_dir, model, 16, children_default(), children_default(),
                                extra_args=("--warm-merge", str(warm_merge)))
    return proc, target, time.perf_counter() - t0


def stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    proc.wait(timeout=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fragments", type=int, default=100, help="fragments stored in the map before the restart")
    ap.add_argument("--wait", type=float, default=15.0, help="seconds between the restart and the first upload")
    ap.add_argument("--warm-merge", type=int, choices=(0, 1), default=1)
    ap.add_argument("--model", default="", help="serve --model ('' = the shipped model)")
    ap.add_argument("--json")
    args = ap.parse_args()

    frags = make_fragments(args.fragments + 4)
    out: dict = {"fragments": args.fragments, "wait_s": args.wait, "warm_merge": args.warm_merge,
                 "model": args.model, "load_average": os.getloadavg()}
    with tempfile.TemporaryDirectory(prefix="sgalign-restart-") as tmp:
        data = Path(tmp) / "data"
        proc, target, _ = start(data, args.model, args.warm_merge)
        try:
            run_level(target, frags[:args.fragments], 8, "fill")
        finally:
            stop(proc)
        proc, target, listening = start(data, args.model, args.warm_merge)
        try:
            time.sleep(args.wait)
            ms = []
            with MapClient(target, timeout=600) as client:
                for i in range(3):
                    t = time.perf_counter()
                    client.upload(frags[args.fragments + i], key=f"after-{i}")
                    ms.append(round(1000 * (time.perf_counter() - t), 1))
                t = time.perf_counter()
                client.upload(frags[args.fragments + 3].replace(map_id="another"), key="another-0")
                new_map = round(1000 * (time.perf_counter() - t), 1)
        finally:
            stop(proc)
    out.update(listening_s=round(listening, 2), uploads_after_restart_ms=ms, first_upload_new_map_ms=new_map)
    print(f"map of {args.fragments} fragments, --warm-merge {args.warm_merge}: listening {listening:.1f} s after "
          f"the start; {args.wait:.0f} s later the uploads into it took {' / '.join(f'{m:.0f}' for m in ms)} ms, "
          f"the first into a new map {new_map:.0f} ms")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
