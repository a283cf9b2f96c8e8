"""Upload throughput of the map server: fragments/s with 1, 4 and 16 concurrent clients.

Each fragment has 30 nodes with P+S+T+R (points, box + edges, caption, referrals), cut from
generated rooms (sgalign_server.data.synthetic) and placed in a random frame. For every
concurrency level a fresh server runs as its own process (`sgalign-server serve`, SQLite in a
temporary data dir, synchronous=FULL), so the clients' Python threads do not share its GIL.
Every upload carries a unique key and is acknowledged only after it is committed.

    .venv/bin/python benchmarks/bench_upload.py [--clients 1 4 16] [--uploads 200] [--model baseline]
        [--encode-processes N] [--merge-process 0|1]   (the server's; default serve's: 1 with two
        or more CPUs; 0 = in the server process)

Prints one table row per level and, with --json FILE, writes the figures. ``--cpu`` adds each
level's CPU per upload of the server process and of its encoder and merge children (from /proc:
what two cores allow is 2,000 ms over their sum).

``--stages N`` also times the stages of N sequential uploads in process (no gRPC): protobuf ->
Fragment decoding, content hash, key lookup, encoder, store transaction, index catch-up, overlap
summary (with its registrations), merge; then N more uploads from ``--stage-threads`` threads, to
show how many uploads the store's group commit puts in one transaction (``--no-server``: only this).

``--bulk N`` also measures durable bulk insert of N random 512-d unit vectors through
``Store.add_fragments`` (30-vector box-only fragments, ``--bulk-batch`` vectors per transaction, a
fresh SQLite file with synchronous=FULL, or ``--bulk-db URL``), each batch followed by
``FaissIndex.sync`` as the server does: vectors/s, store part and index part.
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
from typing import Sequence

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


def start_server(data_dir: Path, model: str, workers: int, encode_processes: int,
                 merge_process: int, extra_args: Sequence[str] = ()) -> tuple[subprocess.Popen, str]:
    """``sgalign-server serve`` as its own process on a free port (``extra_args``: more serve flags);
    returns it once it listens, and its address."""
    cmd = [sys.executable, "-m", "sgalign_server.cli", "--log-level", "WARNING", "serve", "--data-dir", str(data_dir),
           "--port", "0", "--model", model, "--workers", str(workers), "--encode-processes", str(encode_processes),
           "--merge-process", str(merge_process), *extra_args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = proc.stdout.readline()
    if not line.startswith("sgalign-server listening on"):
        proc.kill()
        raise RuntimeError(f"the server did not start: {line!r}")
    return proc, line.split()[-1]


def process_cpu_s(pid: int) -> float:
    """User + system CPU seconds of one process (all its threads) from /proc (Linux)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def child_pids(pid: int) -> list[int]:
    """The direct children of a process (the server's encoder and merge children), from /proc."""
    out: list[int] = []
    for task in sorted(os.listdir(f"/proc/{pid}/task")):
        try:
            out += [int(c) for c in Path(f"/proc/{pid}/task/{task}/children").read_text().split()]
        except OSError:
            pass
    return out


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


class _Stages:
    """Wall time per named stage: wraps callables of live objects (benchmark instrumentation only)."""

    def __init__(self) -> None:
        self.seconds: dict[str, list[float]] = {}

    def wrap(self, obj: object, attr: str, name: str) -> None:
        fn = getattr(obj, attr)
        record = self.seconds.setdefault(name, [])

        def timed(*a, **k):  # noqa: ANN002, ANN003, ANN202
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                record.append(time.perf_counter() - t)

        setattr(obj, attr, timed)

    def wrap_future(self, obj: object, attr: str, name: str) -> None:
        """Like :meth:`wrap` for a callable returning a Future: the time until it is done."""
        fn = getattr(obj, attr)
        record = self.seconds.setdefault(name, [])

        def timed(*a, **k):  # noqa: ANN002, ANN003, ANN202
            t = time.perf_counter()
            fut = fn(*a, **k)
            fut.add_done_callback(lambda _f: record.append(time.perf_counter() - t))
            return fut

        setattr(obj, attr, timed)


def stage_breakdown(fragments: list[Fragment], model: str, uploads: int, threads: int, warmup: int,
                    encode_processes: int = 0, merge_process: int = 0) -> dict:
    """In process (no gRPC): per-stage time of ``uploads`` sequential uploads into a map already
    holding ``warmup`` fragments, then ``uploads`` more from ``threads`` threads (group commit)."""
    import sgalign_server.maps as maps_module
    from sgalign.v1 import fragment_pb2
    from sgalign_client.convert import fragment_to_proto
    from sgalign_server.service import translate
    from sgalign_server.service.app import create_server
    from sgalign_server.service.settings import Settings

    need = warmup + 2 * uploads
    if len(fragments) < need:
        raise SystemExit(f"--stages needs {need} fragments; raise --uploads")
    with tempfile.TemporaryDirectory(prefix="sgalign-stages-") as tmp:
        settings = Settings(data_dir=Path(tmp) / "data", port=0, model=model, workers=max(threads, 1),
                            encode_processes=encode_processes, merge_process=merge_process)
        server, _port = create_server(settings)
        maps = server.maps
        try:
            for i, f in enumerate(fragments[:warmup]):
                maps.upload(f.replace(key=f"warm-{i}"))
            st = _Stages()
            st.wrap(maps_module, "serialized", "serialize (for hash, children)")
            st.wrap(maps_module, "hashed", "content hash")
            st.wrap(maps.store, "find_by_key", "key lookup")
            st.wrap(maps, "_encode", "encode")
            st.wrap(maps.store, "add_fragment", "store transaction")
            st.wrap(maps.index, "sync", "index catch-up")
            st.wrap(maps, "_summary", "overlap summary")
            st.wrap(maps, "_verify", "  of it: registrations")
            st.wrap(maps.index, "search", "  of it: index searches")
            st.wrap(maps.store, "node_refs", "  of it: node lookups")
            st.wrap(maps.merger, "add", "merge (MapMerger.add)")
            if hasattr(maps.merger, "submit_add"):  # merge_process.py: submit to reply
                st.wrap_future(maps.merger, "submit_add", "merge (child, submit to reply)")
            decode, total = [], []
            batch = fragments[warmup:warmup + uploads]
            for i, f in enumerate(batch):
                data = fragment_to_proto(f.replace(key=f"seq-{i}")).SerializeToString()
                t = time.perf_counter()
                frag = translate.decode_fragment(fragment_pb2.Fragment.FromString(data), settings.limits)
                decode.append(time.perf_counter() - t)
                t = time.perf_counter()
                maps.upload(frag)
                total.append(time.perf_counter() - t)
            stages = {"protobuf -> Fragment": decode, **st.seconds}
            per_upload = {k: round(1000 * sum(v) / uploads, 2) for k, v in stages.items()}
            group = getattr(maps.store, "_group", None)
            before = (group.commits, group.items) if group is not None else (0, 0)
            for v in st.seconds.values():
                v.clear()
            rest = fragments[warmup + uploads:warmup + 2 * uploads]
            gate = threading.Barrier(threads)

            def worker(c: int) -> None:
                gate.wait()
                for i, f in enumerate(rest[c::threads]):
                    maps.upload(f.replace(key=f"par-{c}-{i}"))

            pool = [threading.Thread(target=worker, args=(c,)) for c in range(threads)]
            t = time.perf_counter()
            for w in pool:
                w.start()
            for w in pool:
                w.join()
            wall = time.perf_counter() - t
            commits, items = ((group.commits - before[0], group.items - before[1]) if group is not None else (0, 0))
            threaded = {k: round(1000 * sum(v) / len(rest), 2) for k, v in st.seconds.items()}
        finally:
            maps.store.close()
            for part in (maps.encoder, maps.merger):  # child processes, if any
                close = getattr(part, "close", None)
                if close is not None:
                    close()
    return {"uploads": uploads, "encode_processes": encode_processes, "merge_process": merge_process,
            "map_fragments_before": warmup, "median_upload_ms": round(1000 * float(np.median(total)), 2),
            "mean_upload_ms": round(1000 * float(np.mean(total)), 2), "per_upload_ms": per_upload,
            "threads": threads, "threaded_fragments_per_s": round(len(rest) / wall, 2),
            "threaded_stage_wall_ms": threaded,
            "group_commit": {"uploads": items, "transactions": commits,
                             "uploads_per_transaction": round(items / commits, 2) if commits else None}}


def bulk_insert(n: int, batch: int, db: str = "", dim: int = 512, seed: int = 0) -> dict:
    """Durable insert of ``n`` vectors via Store.add_fragments, ``batch`` vectors per transaction."""
    from sgalign_client.fragment import Box, Node
    from sgalign_server.index import FaissIndex
    from sgalign_server.store import Store

    rng = np.random.default_rng(seed)
    vectors = rng.normal(size=(n, dim)).astype(np.float32)
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    nodes = tuple(Node(id=f"n{j}", box=Box(center=[j, 0.0, 0.0], size=[1.0, 1.0, 1.0])) for j in range(30))
    items = [(Fragment(nodes=nodes[:len(vectors[s:s + 30])], map_id="bulk", session=f"robot{i % 4}", key=f"f{i}"),
              vectors[s:s + 30], f"h{i}") for i, s in enumerate(range(0, n, 30))]
    per = max(1, batch // 30)
    with tempfile.TemporaryDirectory(prefix="sgalign-bulk-") as tmp:
        store = Store.open(db or Store.sqlite_url(Path(tmp)))
        index = FaissIndex(dim, exact_max=50_000, nprobe=16, model_version="bench-v1")
        store_s = index_s = 0.0
        t0 = time.perf_counter()
        for b in range(0, len(items), per):
            t = time.perf_counter()
            store.add_fragments(items[b:b + per], "bench-v1")
            store_s += time.perf_counter() - t
            t = time.perf_counter()
            index.sync(store)
            index_s += time.perf_counter() - t
        wall = time.perf_counter() - t0
        assert len(index) == n and store.last_seq() == len(items)
        store.close()
    return {"vectors": n, "dim": dim, "vectors_per_transaction": per * 30, "transactions": -(-len(items) // per),
            "seconds": round(wall, 2), "vectors_per_s": round(n / wall), "store_s": round(store_s, 2),
            "store_vectors_per_s": round(n / store_s), "index_s": round(index_s, 2),
            "db": "postgresql" if db.startswith("postgresql") else "sqlite"}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--uploads", type=int, default=200, help="timed uploads per level (default %(default)s)")
    ap.add_argument("--warmup", type=int, default=10, help="untimed uploads first (default %(default)s)")
    ap.add_argument("--model", default="", help="'baseline', a checkpoint path, or '' (default) for the shipped model")
    ap.add_argument("--workers", type=int, default=16, help="server request threads (default %(default)s)")
    ap.add_argument("--encode-processes", type=int, default=None,
                    help="the server's --encode-processes, also used by --stages (default: serve's, "
                         "1 with two or more CPUs)")
    ap.add_argument("--merge-process", type=int, choices=(0, 1), default=None,
                    help="the server's --merge-process, also used by --stages (default: serve's, "
                         "1 with two or more CPUs)")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    ap.add_argument("--cpu", action="store_true",
                    help="also report the CPU per upload of the server and of each child process (Linux /proc)")
    ap.add_argument("--stages", type=int, default=0, metavar="N",
                    help="also time the stages of N in-process uploads (default: off)")
    ap.add_argument("--stage-threads", type=int, default=16, help="threads of the in-process group-commit run")
    ap.add_argument("--no-server", action="store_true", help="skip the server runs (only --stages / --bulk)")
    ap.add_argument("--bulk", type=int, default=0, metavar="N", help="also time durable bulk insert of N vectors")
    ap.add_argument("--bulk-batch", type=int, default=990, help="vectors per add_fragments transaction")
    ap.add_argument("--bulk-db", default="", help="database URL for --bulk (default: a fresh SQLite file)")
    args = ap.parse_args(argv)
    from sgalign_server.service.child import children_default  # serve's default for both

    if args.encode_processes is None:
        args.encode_processes = children_default()
    if args.merge_process is None:
        args.merge_process = children_default()

    fragments = make_fragments(max(args.uploads + args.warmup, args.warmup + 2 * args.stages))
    size = len(__import__("sgalign_client.convert", fromlist=["_"]).fragment_to_proto(fragments[0]).SerializeToString())
    print(f"{len(fragments)} fragments of 30 nodes (P+S+T+R), {size / 1024:.0f} KiB each; model {args.model!r}; "
          f"{os.cpu_count()} CPUs; {args.encode_processes} encoder process(es), merge process {args.merge_process}",
          flush=True)
    results = []
    for clients in ([] if args.no_server else args.clients):
        with tempfile.TemporaryDirectory(prefix="sgalign-bench-") as tmp:
            proc, target = start_server(Path(tmp) / "data", args.model, args.workers, args.encode_processes,
                                        args.merge_process)
            try:
                run_level(target, fragments[:args.warmup], 1, "warm")
                pids = [proc.pid] + child_pids(proc.pid) if args.cpu else []
                before = [process_cpu_s(p) for p in pids]
                r = run_level(target, fragments[args.warmup:], clients, "run")
                if pids:  # CPU per acknowledged upload: server, then its children (encoder, merge)
                    names = ["server"] + [Path(f"/proc/{p}/cmdline").read_text().split("\0")[2].rsplit(".", 1)[-1]
                                          for p in pids[1:]]
                    r["cpu_ms_per_upload"] = {n: round((process_cpu_s(p) - b) * 1000 / max(r["uploads"], 1), 2)
                                              for n, p, b in zip(names, pids, before)}
            finally:
                proc.terminate()
                proc.wait(timeout=60)
        results.append(r)
        print(f"clients {clients:>3}: {r['fragments_per_s']:>7.1f} fragments/s ({r['nodes_per_s']:.0f} nodes/s), "
              f"latency p50 {r['p50_ms']} ms p99 {r['p99_ms']} ms, {r['uploads']} uploads in {r['seconds']} s, "
              f"{r['errors']} errors", flush=True)
        if "cpu_ms_per_upload" in r:
            cpu = r["cpu_ms_per_upload"]
            print(f"             CPU per upload {sum(cpu.values()):.1f} ms: "
                  + " + ".join(f"{n} {ms:.1f}" for n, ms in cpu.items()), flush=True)
    out: dict = {"model": args.model, "encode_processes": args.encode_processes, "merge_process": args.merge_process,
                 "results": results}
    if args.stages:
        out["stages"] = stages = stage_breakdown(fragments, args.model, args.stages, args.stage_threads, args.warmup,
                                                 args.encode_processes, args.merge_process)
        print(f"stages of {args.stages} sequential in-process uploads into a map of {args.warmup}+ fragments, "
              f"{args.encode_processes} encoder process(es), merge process {args.merge_process} "
              f"(median upload {stages['median_upload_ms']} ms, mean {stages['mean_upload_ms']} ms); "
              f"then the wall time of each stage with {args.stage_threads} threads:", flush=True)
        for name, ms in stages["per_upload_ms"].items():
            print(f"  {name:<26} {ms:>9.2f} ms/upload {stages['threaded_stage_wall_ms'].get(name, float('nan')):>9.2f}")
        g = stages["group_commit"]
        print(f"then {args.stages} uploads from {args.stage_threads} threads in process: "
              f"{stages['threaded_fragments_per_s']} fragments/s, {g['uploads']} uploads in {g['transactions']} "
              f"store transactions ({g['uploads_per_transaction']} per transaction)", flush=True)
    if args.bulk:
        out["bulk"] = b = bulk_insert(args.bulk, args.bulk_batch, args.bulk_db)
        print(f"bulk insert ({b['db']}): {b['vectors']} vectors of {b['dim']} in {b['transactions']} transactions of "
              f"{b['vectors_per_transaction']}: {b['seconds']} s, {b['vectors_per_s']:,} vectors/s durable "
              f"(store {b['store_s']} s = {b['store_vectors_per_s']:,}/s, index sync {b['index_s']} s)", flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
