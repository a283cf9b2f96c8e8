"""Store + FAISS index benchmark: durable ingest, MatchNodes-style search latency, IVF recall,
memory per stored node, rebuild and snapshot load time, cold start. Not part of the test suite.

    .venv/bin/python benchmarks/bench_index.py --sizes 10000 100000 [--store sqlite|postgres]
    .venv/bin/python benchmarks/bench_index.py --index-only --sizes 1000000 --nprobes 4 8 16 --thread-counts 1 2
    .venv/bin/python benchmarks/bench_index.py --real 1201 --real-cache /tmp/real.npz   # recall on real embeddings

Data: synthetic clustered unit vectors (D = 512, the model's joint space) shaped like a shared
map: 64 semantic classes, one object per ~20 stored nodes, each stored node a noisy view of its
object (several robots seeing the same chair). Queries are fresh noisy views of stored objects,
30 per call (one fragment's nodes). Real embeddings would be more clustered still; uniform random
vectors are the worst case for IVF and not what a map holds.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import faiss
import numpy as np

from sgalign_client.fragment import Box, Fragment, Node
from sgalign_server.index import FaissIndex
from sgalign_server.store import Store

DIM = 512
QUERY_NODES = 30
FRAGMENT_NODES = 30


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def make_data(n: int, dim: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(stored vectors float32 (n, dim), object centres float32 (n_objects, dim))."""
    classes = unit(rng.normal(size=(64, dim)))
    n_obj = max(1, n // 20)
    objects = unit(classes[rng.integers(0, 64, n_obj)] + 0.8 * rng.normal(size=(n_obj, dim)) / np.sqrt(dim))
    stored = np.empty((n, dim), np.float32)
    for start in range(0, n, 50_000):
        m = min(50_000, n - start)
        views = objects[rng.integers(0, n_obj, m)] + 0.5 * rng.normal(size=(m, dim)).astype(np.float32) / np.sqrt(dim)
        stored[start:start + m] = unit(views)
    return stored, objects


def queries_for(objects: np.ndarray, rng: np.random.Generator, batches: int) -> list[np.ndarray]:
    out = []
    for _ in range(batches):
        picks = objects[rng.integers(0, len(objects), QUERY_NODES)]
        out.append(unit(picks + 0.5 * rng.normal(size=picks.shape) / np.sqrt(objects.shape[1])))
    return out


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def timed_search(index: FaissIndex, batches: list[np.ndarray], k: int = 10,
                 map_id: str = "bench") -> tuple[dict, list[np.ndarray]]:
    """({p50_ms, p99_ms} of one search call (one batch), the ids (Q, k) of each call)."""
    index.search(batches[0], k, map_ids=[map_id])  # warm up
    times, found = [], []
    for q in batches:
        t = time.perf_counter()
        _, ids = index.search(q, k, map_ids=[map_id])
        times.append((time.perf_counter() - t) * 1000)
        found.append(ids)
    stats = {"p50_ms": round(float(np.percentile(times, 50)), 2), "p99_ms": round(float(np.percentile(times, 99)), 2)}
    return stats, found


def ivf_sweep(index: FaissIndex, batches: list[np.ndarray], exact_ids: list[np.ndarray], nprobes: list[int],
              thread_counts: list[int], map_id: str = "bench") -> dict:
    """Latency and recall@10 per (nprobe, FAISS threads) of an IVF index; restores its nprobe."""
    out, keep = {}, (index.nprobe, index.threads, index.idle_threads)
    for threads in thread_counts:
        index.threads = index.idle_threads = threads
        for nprobe in nprobes:
            index.nprobe = nprobe
            stats, found = timed_search(index, batches, map_id=map_id)
            out[f"nprobe{nprobe}_threads{threads}"] = {**stats, "recall@10": recall_at_10(found, exact_ids)}
    index.nprobe, index.threads, index.idle_threads = keep
    return out


def recall_at_10(approx: list[np.ndarray], exact: list[np.ndarray]) -> float:
    hits = sum(len(set(x) & set(y)) for a, e in zip(approx, exact) for x, y in zip(a, e))
    return round(hits / sum(e.size for e in exact), 4)


def ingest(store: Store, vectors: np.ndarray, prefix: str = "f", bulk: int = 1) -> tuple[float, np.ndarray]:
    """Durable uploads of 30-node fragments; (s, ids). ``bulk`` = 1: one ``add_fragment`` (one
    committed transaction) per fragment; more: ``add_fragments`` of that many fragments per
    transaction (group commit). Either way everything is committed (synchronous=FULL) on return."""
    ids = []
    t = time.perf_counter()
    pending: list = []

    def flush() -> None:
        if pending:
            for stored in store.add_fragments(pending, "bench-v1"):
                ids.extend(stored.node_ids)
            pending.clear()

    for i, start in enumerate(range(0, len(vectors), FRAGMENT_NODES)):
        chunk = vectors[start:start + FRAGMENT_NODES]
        nodes = tuple(Node(id=f"n{j}", box=Box(center=[j, 0.0, 0.0], size=[1.0, 1.0, 1.0])) for j in range(len(chunk)))
        frag = Fragment(nodes=nodes, map_id="bench", session=f"robot{i % 4}", key=f"{prefix}{i}")
        if bulk <= 1:
            ids.extend(store.add_fragment(frag, chunk, "bench-v1", f"h{i}").node_ids)
            continue
        pending.append((frag, chunk, f"h{i}"))
        if len(pending) >= bulk:
            flush()
    flush()
    return time.perf_counter() - t, np.array(ids, dtype=np.int64)


def cold_start_child(url: str, snapshot: str, exact_max: int) -> None:
    """In a fresh process: open the store and the index (snapshot load + replay); prints JSON."""
    t0 = time.perf_counter()
    store = Store.open(url)
    t1 = time.perf_counter()
    index = FaissIndex.open(store, snapshot, DIM, "bench-v1", exact_max=exact_max)
    t2 = time.perf_counter()
    q = unit(np.random.default_rng(0).normal(size=(QUERY_NODES, DIM)))
    index.search(q, 10, map_ids=["bench"])
    t3 = time.perf_counter()
    print(json.dumps({"store_open_s": round(t1 - t0, 2), "index_open_s": round(t2 - t1, 2),
                      "first_search_ms": round((t3 - t2) * 1000, 1), "vectors": len(index),
                      "rss_bytes": rss_bytes()}))
    store.close()


def run_size(n: int, args: argparse.Namespace, workdir: Path) -> dict:
    rng = np.random.default_rng(n)
    vectors, objects = make_data(n, DIM, rng)
    batches = queries_for(objects, rng, args.queries)
    result: dict = {"n": n, "dim": DIM}

    if args.index_only:  # no store: the index's own add path (trains IVF above exact_max)
        ids = np.arange(n, dtype=np.int64)
        exact_ids = exact_search(ids, vectors, batches)
        ivf = FaissIndex(DIM, exact_max=args.exact_max, nlist=args.nlist, model_version="bench-v1",
                         background_retrain=False)  # train inline: the add time includes it
        before, t = rss_bytes(), time.perf_counter()
        for start in range(0, n, 100_000):  # the last add crosses exact_max and trains
            ivf.add("bench", ids[start:start + 100_000], vectors[start:start + 100_000])
        result["index_add_s"] = round(time.perf_counter() - t, 2)
        result["index_memory_bytes_per_node"] = round((rss_bytes() - before) / n)
        result["index_kind"], result["nlist"] = ivf.kind("bench"), ivf._shards["bench"].nlist
        result["search"] = ivf_sweep(ivf, batches, exact_ids, args.nprobes, args.thread_counts)
        result["load_average_1m"] = round(os.getloadavg()[0], 2)
        return result

    url = Store.sqlite_url(workdir / f"store-{n}") if args.store == "sqlite" else args.pg_url
    store = Store.open(url)
    if args.store == "postgres":
        from sgalign_server.store.testing import reset_store
        reset_store(store)
    seconds, ids = ingest(store, vectors, bulk=args.bulk)
    result["store"] = args.store
    result["ingest_fragments_per_transaction"] = args.bulk
    result["ingest_s"] = round(seconds, 2)
    result["ingest_fragments_per_s"] = round(len(vectors) / FRAGMENT_NODES / seconds, 1)
    result["ingest_vectors_per_s"] = round(len(vectors) / seconds)
    result["load_average_1m_after_ingest"] = round(os.getloadavg()[0], 2)

    exact = FaissIndex(DIM, exact_max=10**9, model_version="bench-v1", threads=1)
    before = rss_bytes()
    exact.add("bench", ids, vectors)
    result["exact_memory_bytes_per_node"] = round((rss_bytes() - before) / n)
    result["exact_latency"], exact_ids = timed_search(exact, batches)
    del exact

    snap = workdir / f"index-{n}.snapshot"
    t = time.perf_counter()
    ivf = FaissIndex(DIM, exact_max=args.exact_max, nlist=args.nlist, model_version="bench-v1")
    before = rss_bytes()
    ivf.rebuild(store)
    result["rebuild_s"] = round(time.perf_counter() - t, 2)
    result["index_kind"] = ivf.kind("bench")
    if ivf.kind("bench") == "ivf":
        result["ivf_memory_bytes_per_node"] = round((rss_bytes() - before) / n)
        result["nlist"] = ivf._shards["bench"].nlist
        result["search"] = ivf_sweep(ivf, batches, exact_ids, args.nprobes, args.thread_counts)
    result["load_average_1m_after_search"] = round(os.getloadavg()[0], 2)
    t = time.perf_counter()
    ivf.save(snap)
    result["snapshot_save_s"] = round(time.perf_counter() - t, 2)
    result["snapshot_bytes_per_node"] = round(snap.stat().st_size / n)
    del ivf
    t = time.perf_counter()
    FaissIndex.load(snap)
    result["snapshot_load_s"] = round(time.perf_counter() - t, 2)
    # Cold start, end to end in a fresh process: store open + snapshot load + replay of 1 % more
    # uploads made after the snapshot, then one search.
    extra, _ = make_data(max(FRAGMENT_NODES, n // 100), DIM, rng)
    ingest(store, extra, prefix="late", bulk=args.bulk)
    store.close()
    t = time.perf_counter()
    child = subprocess.run([sys.executable, __file__, "--cold-start-child", url, str(snap), str(args.exact_max)],
                           check=True, capture_output=True, text=True)
    result["cold_start_process_s"] = round(time.perf_counter() - t, 2)  # includes Python + imports
    result["cold_start"] = json.loads(child.stdout.strip().splitlines()[-1])
    assert result["cold_start"]["vectors"] == n + len(extra)
    result["load_average_1m"] = round(os.getloadavg()[0], 2)  # the machine is shared: context
    return result


def exact_search(ids: np.ndarray, vectors: np.ndarray, batches: list[np.ndarray]) -> list[np.ndarray]:
    exact = FaissIndex(DIM, exact_max=10**9, model_version="bench-v1")
    exact.add("bench", ids, vectors)
    return [exact.search(q, 10, map_ids=["bench"])[1] for q in batches]


def real_embeddings(scans: int, cache: Path | None, seed: int = 0) -> dict:
    """Embeddings of real data by the shipped model: the first ``scans`` ScanNet train layouts
    (../shared/data), each cut into 3 overlapping fragments (cut_scenario, derived structure edges
    and captions, as three robots would see the room). Fragments of robots 1 and 2 are stored;
    each robot-3 fragment is one query batch. Cached in ``cache`` (outside the repository)."""
    if cache is not None and cache.exists():
        data = np.load(cache, allow_pickle=False)
        return {k: data[k] for k in data.files}
    import glob

    import torch

    from sgalign_client.io.scannet import load_scannet_layout
    from sgalign_server.data.scenarios import cut_scenario
    from sgalign_server.service.app import load_model

    torch.set_num_threads(1)
    root = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "scannet-layouts" / "train"
    files = sorted(glob.glob(str(root / "*.json")))[:scans]
    if not files:
        raise SystemExit(f"no ScanNet layouts under {root}")
    encoder = load_model("")
    rng = np.random.default_rng(seed)
    stored, queries, qsizes = [], [], []
    for start in range(0, len(files), 32):
        frags, robots = [], []
        for f in files[start:start + 32]:
            scenario = cut_scenario(load_scannet_layout(f, map_id="real"), 3, rng, derive=("S", "T"))
            for r, frag in enumerate(scenario.fragments):
                if frag.nodes:
                    frags.append(frag)
                    robots.append(r)
        for r, vecs in zip(robots, encoder.encode_many(frags)):
            if r < 2:
                stored.append(vecs)
            else:
                queries.append(vecs[:QUERY_NODES])
                qsizes.append(min(len(vecs), QUERY_NODES))
        print(f"encoded {min(start + 32, len(files))}/{len(files)} scans", file=sys.stderr, flush=True)
    data = {"stored": np.concatenate(stored).astype(np.float32), "queries": np.concatenate(queries).astype(np.float32),
            "query_sizes": np.array(qsizes, np.int64), "model_version": np.array(encoder.version),
            "scans": np.array(len(files))}
    if cache is not None:
        np.savez(cache, **data)
    return data


def run_real(args: argparse.Namespace) -> dict:
    data = real_embeddings(args.real, args.real_cache)
    vectors = data["stored"]
    n = len(vectors)
    bounds = np.cumsum(np.r_[0, data["query_sizes"]])
    batches = [data["queries"][a:b] for a, b in zip(bounds[:-1], bounds[1:])]
    ids = np.arange(n, dtype=np.int64)
    exact_ids = exact_search(ids, vectors, batches)
    result = {"real_scans": int(data["scans"]), "model_version": str(data["model_version"]), "stored_vectors": n,
              "query_batches": len(batches), "query_vectors": int(bounds[-1])}
    from sgalign_server.index.shard import default_nlist

    for nlist in sorted({default_nlist(n), *(args.real_nlists or [])}):
        index = FaissIndex(DIM, exact_max=0, nlist=nlist, model_version=str(data["model_version"]), threads=1,
                           background_retrain=False)
        index.add("real", ids, vectors)
        assert index.kind("real") == "ivf"
        result[f"ivf{nlist}"] = {"vectors_per_list": round(n / nlist, 1),
                                 **ivf_sweep(index, batches, exact_ids, args.nprobes, [1], map_id="real")}
    result["load_average_1m"] = round(os.getloadavg()[0], 2)
    return result


def snapshot_only(n: int, workdir: Path) -> dict:
    """Save and load of a snapshot of n vectors (exact index; IVF files are the same size)."""
    rng = np.random.default_rng(n)
    index = FaissIndex(DIM, exact_max=10**9, model_version="bench-v1")
    for start in range(0, n, 100_000):
        m = min(100_000, n - start)
        index.add("bench", np.arange(start, start + m), rng.normal(size=(m, DIM)).astype(np.float32))
    path = workdir / "snapshot-only.snapshot"
    t = time.perf_counter()
    index.save(path)
    save_s = time.perf_counter() - t
    del index
    t = time.perf_counter()
    loaded = FaissIndex.load(path)
    load_s = time.perf_counter() - t
    assert len(loaded) == n
    return {"n": n, "snapshot_save_s": round(save_s, 2), "snapshot_load_s": round(load_s, 2),
            "snapshot_bytes_per_node": round(path.stat().st_size / n), "load_average_1m": round(os.getloadavg()[0], 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000])
    parser.add_argument("--store", choices=["sqlite", "postgres"], default="sqlite")
    parser.add_argument("--pg-url", default="postgresql+psycopg://postgres@127.0.0.1:5432/test")
    parser.add_argument("--exact-max", type=int, default=50_000, help="IVF above this many vectors per map")
    parser.add_argument("--nprobes", type=int, nargs="+", default=[8, 16, 32])
    parser.add_argument("--queries", type=int, default=200, help="30-node query batches per measurement")
    parser.add_argument("--thread-counts", type=int, nargs="+", default=[1],
                        help="FAISS OpenMP threads per search to time the IVF with (the server runs 1)")
    parser.add_argument("--nlist", type=int, default=None, help="IVF lists (default: the index's own choice)")
    parser.add_argument("--bulk", type=int, default=1,
                        help="fragments per committed transaction when ingesting (1: one upload each)")
    parser.add_argument("--index-only", action="store_true", help="no store: the index's add path only")
    parser.add_argument("--snapshot-only", action="store_true", help="only time snapshot save/load of each size")
    parser.add_argument("--real", type=int, default=0, metavar="SCANS",
                        help="recall of the IVF on real embeddings of this many ScanNet layouts instead")
    parser.add_argument("--real-cache", type=Path, default=None, help="cache of those embeddings (.npz)")
    parser.add_argument("--real-nlists", type=int, nargs="*", default=None, help="IVF lists to try besides the default")
    parser.add_argument("--cold-start-child", nargs=3, metavar=("URL", "SNAPSHOT", "EXACT_MAX"), help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, default=None, help="also write the results as JSON here")
    args = parser.parse_args()
    faiss.omp_set_num_threads(1)
    if args.cold_start_child:
        url, snap, exact_max = args.cold_start_child
        cold_start_child(url, snap, int(exact_max))
        return
    results = []
    if args.real:
        res = run_real(args)
        print(json.dumps(res), flush=True)
        results.append(res)
    with tempfile.TemporaryDirectory(prefix="sgalign-bench-") as tmp:
        for n in args.sizes if not args.real else []:
            res = snapshot_only(n, Path(tmp)) if args.snapshot_only else run_size(n, args, Path(tmp))
            print(json.dumps(res), flush=True)
            results.append(res)
    meta = {"machine": f"{platform.machine()}, {os.cpu_count()} cpus", "python": platform.python_version(),
            "faiss": faiss.__version__, "load_average": os.getloadavg(), "argv": sys.argv[1:]}
    if args.out:
        args.out.write_text(json.dumps({"meta": meta, "results": results}, indent=2))


if __name__ == "__main__":
    main()
