"""First uploads after a restart: a map of N stored fragments, the server stopped and started again.

A map's merge state is rebuilt from the store after a start (map_merge.py); ``serve`` does it in
the background right after it starts listening (``--warm-merge 1``, the default) and warms the
encoder up, or, with ``--warm-merge 0``, on the map's first use. This measures what a robot sees:
``sgalign-server serve`` as its own process (SQLite in a temporary data dir, the bench's encoder
and merge children), N of the upload benchmark's 30-node P+S+T+R fragments uploaded from 8
clients, a graceful stop, a new start on the same data, a wait, then three uploads into that map
and one into a new map, one client.

    .venv/bin/python benchmarks/bench_restart.py [--fragments 100] [--wait 15] [--warm-merge 0|1]
        [--model ''] [--rebuild-runs 3] [--json out.json]

Then, on the stopped server's data, the map's merge state is built in this process as a start
builds it, ``--rebuild-runs`` times each way: from the merge records (merge_records.py, the
default) and by merging every fragment again (a merger without records): seconds, medians.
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


def rebuild_seconds(data_dir: Path, model: str, runs: int) -> dict[str, float]:
    """Seconds to build the stored map's merge state (medians of ``runs``): replayed from its merge
    records, and merged again fragment by fragment (what a start did before the records)."""
    import statistics

    from sgalign_server.map_merge import MapMerger
    from sgalign_server.merge_records import RecordBook, fingerprint
    from sgalign_server.service.app import load_model, merge_config_of
    from sgalign_server.store import Store

    store = Store.open(Store.sqlite_url(data_dir), create=False, group_commit=False)
    try:
        encoder = load_model(model)
        config = merge_config_of(encoder)
        book = RecordBook(store, fingerprint(config, encoder.version))
        out = {}
        for name, records in (("replayed_s", book), ("merged_again_s", None)):
            times = []
            for _ in range(runs):
                merger = MapMerger(lambda fid: store.fragment_with_embeddings(fid, encoder.version),
                                   lambda map_id: store.list_fragments(map_id=map_id), config, records=records)
                t = time.perf_counter()
                merger.warm(["bench"])
                times.append(time.perf_counter() - t)
                if records is not None:
                    out["replayed_fragments"] = merger.replayed("bench")
            out[name] = round(statistics.median(times), 3)
        return out
    finally:
        store.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fragments", type=int, default=100, help="fragments stored in the map before the restart")
    ap.add_argument("--wait", type=float, default=15.0, help="seconds between the restart and the first upload")
    ap.add_argument("--warm-merge", type=int, choices=(0, 1), default=1)
    ap.add_argument("--model", default="", help="serve --model ('' = the shipped model)")
    ap.add_argument("--rebuild-runs", type=int, default=3, help="in-process builds of the map's state each way (0: none)")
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
        rebuild = rebuild_seconds(data, args.model, args.rebuild_runs) if args.rebuild_runs > 0 else {}
    out.update(listening_s=round(listening, 2), uploads_after_restart_ms=ms, first_upload_new_map_ms=new_map,
               rebuild=rebuild)
    print(f"map of {args.fragments} fragments, --warm-merge {args.warm_merge}: listening {listening:.1f} s after "
          f"the start; {args.wait:.0f} s later the uploads into it took {' / '.join(f'{m:.0f}' for m in ms)} ms, "
          f"the first into a new map {new_map:.0f} ms")
    if rebuild:
        print(f"the map's merge state built in process ({rebuild['replayed_fragments']} fragments from their records): "
              f"replayed {rebuild['replayed_s']:.2f} s, merged again {rebuild['merged_again_s']:.2f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
