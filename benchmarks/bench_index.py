"""Store + FAISS index benchmark: durable ingest, MatchNodes-style search latency, IVF recall,
memory per stored node, rebuild and snapshot load time. Not part of the test suite.

    .venv/bin/python benchmarks/bench_index.py --sizes 10000 100000 [--store sqlite|postgres]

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


def timed_search(index: FaissIndex, batches: list[np.ndarray], k: int = 10) -> tuple[dict, list[np.ndarray]]:
    """({p50_ms, p99_ms} of one 30-query search call, the ids (30, k) of each call)."""
    index.search(batches[0], k, map_ids=["bench"])  # warm up
    times, found = [], []
    for q in batches:
        t = time.perf_counter()
        _, ids = index.search(q, k, map_ids=["bench"])
        times.append((time.perf_counter() - t) * 1000)
        found.append(ids)
    stats = {"p50_ms": round(float(np.percentile(times, 50)), 2), "p99_ms": round(float(np.percentile(times, 99)), 2)}
    return stats, found


def recall_at_10(approx: list[np.ndarray], exact: list[np.ndarray]) -> float:
    hits = sum(len(set(x) & set(y)) for a, e in zip(approx, exact) for x, y in zip(a, e))
    return round(hits / sum(e.size for e in exact), 4)


def ingest(store: Store, vectors: np.ndarray, prefix: str = "f") -> tuple[float, np.ndarray]:
    """Durable uploads of 30-node fragments (each its own committed transaction); (s, ids)."""
    ids = []
    t = time.perf_counter()
    for i, start in enumerate(range(0, len(vectors), FRAGMENT_NODES)):
        chunk = vectors[start:start + FRAGMENT_NODES]
        nodes = tuple(Node(id=f"n{j}", box=Box(center=[j, 0.0, 0.0], size=[1.0, 1.0, 1.0])) for j in range(len(chunk)))
        frag = Fragment(nodes=nodes, map_id="bench", session=f"robot{i % 4}", key=f"{prefix}{i}")
        ids.extend(store.add_fragment(frag, chunk, "bench-v1", f"h{i}").node_ids)
    return time.perf_counter() - t, np.array(ids, dtype=np.int64)


def run_size(n: int, args: argparse.Namespace, workdir: Path) -> dict:
    rng = np.random.default_rng(n)
    vectors, objects = make_data(n, DIM, rng)
    batches = queries_for(objects, rng, args.queries)
    result: dict = {"n": n, "dim": DIM}

    url = Store.sqlite_url(workdir / f"store-{n}") if args.store == "sqlite" else args.pg_url
    store = Store.open(url)
    if args.store == "postgres":
        from sgalign_server.store.testing import reset_store
        reset_store(store)
    seconds, ids = ingest(store, vectors)
    result["store"] = args.store
    result["ingest_s"] = round(seconds, 2)
    result["ingest_fragments_per_s"] = round(len(vectors) / FRAGMENT_NODES / seconds, 1)
    result["ingest_vectors_per_s"] = round(len(vectors) / seconds)

    exact = FaissIndex(DIM, exact_max=10**9, model_version="bench-v1")
    before = rss_bytes()
    exact.add("bench", ids, vectors)
    result["exact_memory_bytes_per_node"] = round((rss_bytes() - before) / n)
    result["exact_latency"], exact_ids = timed_search(exact, batches)
    del exact

    snap = workdir / f"index-{n}.snapshot"
    t = time.perf_counter()
    ivf = FaissIndex(DIM, exact_max=args.exact_max, nprobe=16, model_version="bench-v1")
    before = rss_bytes()
    ivf.rebuild(store)
    result["rebuild_s"] = round(time.perf_counter() - t, 2)
    result["index_kind"] = ivf.kind("bench")
    if ivf.kind("bench") == "ivf":
        result["ivf_memory_bytes_per_node"] = round((rss_bytes() - before) / n)
        result["nlist"] = ivf._shards["bench"].nlist
        for nprobe in args.nprobes:
            ivf.nprobe = nprobe
            stats, ids_found = timed_search(ivf, batches)
            result[f"ivf_nprobe{nprobe}"] = {**stats, "recall@10": recall_at_10(ids_found, exact_ids)}
        ivf.nprobe = 16
    t = time.perf_counter()
    ivf.save(snap)
    result["snapshot_save_s"] = round(time.perf_counter() - t, 2)
    result["snapshot_bytes_per_node"] = round(snap.stat().st_size / n)
    t = time.perf_counter()
    FaissIndex.load(snap)
    result["snapshot_load_s"] = round(time.perf_counter() - t, 2)
    # Cold start: snapshot + replay of the last 1% of uploads made after it.
    extra, _ = make_data(max(FRAGMENT_NODES, n // 100), DIM, rng)
    ingest(store, extra, prefix="late")
    t = time.perf_counter()
    reopened = FaissIndex.open(store, snap, DIM, "bench-v1", exact_max=args.exact_max)
    result["cold_start_s"] = round(time.perf_counter() - t, 2)
    assert len(reopened) == n + len(extra)
    store.close()
    result["load_average_1m"] = round(os.getloadavg()[0], 2)  # the machine is shared: context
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
    parser.add_argument("--threads", type=int, default=0, help="FAISS OpenMP threads (0: FAISS's default)")
    parser.add_argument("--snapshot-only", action="store_true", help="only time snapshot save/load of each size")
    parser.add_argument("--out", type=Path, default=None, help="also write the results as JSON here")
    args = parser.parse_args()
    if args.threads:
        faiss.omp_set_num_threads(args.threads)
    results = []
    with tempfile.TemporaryDirectory(prefix="sgalign-bench-") as tmp:
        for n in args.sizes:
            res = snapshot_only(n, Path(tmp)) if args.snapshot_only else run_size(n, args, Path(tmp))
            print(json.dumps(res), flush=True)
            results.append(res)
    meta = {"machine": f"{platform.machine()}, {os.cpu_count()} cpus", "python": platform.python_version(),
            "faiss_threads": faiss.omp_get_max_threads(), "load_average": os.getloadavg()}
    if args.out:
        args.out.write_text(json.dumps({"meta": meta, "results": results}, indent=2))


if __name__ == "__main__":
    main()
