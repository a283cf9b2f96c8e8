"""Vector stores side by side: this project's store + FAISS index, Chroma's persistent client and
Milvus Lite, in one run on the same vectors. Not part of the test suite.

    python benchmarks/bench_vector_stores.py --n 100000 [--systems ours chroma milvus] [--json out.json]

Needs chromadb, pymilvus and milvus-lite beside this project (the `bench` and `milvus` extras);
run it from a venv that holds them (docs/BENCHMARKS.md, "Vector stores side by side").

Data: the clustered 512-d float32 unit vectors of benchmarks/bench_index.py (`make_data`).
Per system: durable insert throughput, latency of one 32-query batch and of single queries
(p50/p99, top 10), recall@10 against exact numpy search, and bytes on disk.

- ours: 30-vector fragments into the store, committed (SQLite WAL + synchronous=FULL) before the
  call returns, each call followed by `FaissIndex.sync(store)` (the index catches up, so what was
  inserted is searchable): with --batch 30 one `Store.add_fragment` per fragment (what one upload
  does), with a larger --batch one `Store.add_fragments` of --batch/30 fragments per call (group
  commit: one transaction and fsync for all of them). The index switches exact -> IVF at 50,000
  vectors, trained in the background (the insert goes on against the exact shard meanwhile;
  `ivf_ready_s` is when the IVF was swapped in; --inline-retrain trains inside the insert
  instead); queries are timed at each --nprobe. Also the index-only add (no store).
- chroma: `PersistentClient` in a temp dir, one collection with cosine HNSW space, `add` in
  batches of --batch vectors.
- milvus: `MilvusClient` on a local .db file (Milvus Lite), FLAT/IP index (what our Milvus backend
  uses), `insert` in batches of --batch rows, then `flush`.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_index import DIM, make_data, unit  # noqa: E402  - the shared data generator

K = 10
BATCH_QUERIES = 32
FRAGMENT_NODES = 30

#: search(queries float32 (Q, D)) -> positions int64 (Q, K) into the stored vectors.
SearchFn = Callable[[np.ndarray], np.ndarray]


def dir_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in sorted(path.rglob("*")) if f.is_file())


def make_queries(objects: np.ndarray, rng: np.random.Generator, count: int) -> np.ndarray:
    """Fresh noisy views of stored objects: float32 (count, D)."""
    picks = objects[rng.integers(0, len(objects), count)]
    return unit(picks + 0.5 * rng.normal(size=picks.shape) / np.sqrt(objects.shape[1]))


def exact_top_k(vectors: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Positions int64 (Q, K) of the exact top K by inner product (= cosine on unit vectors)."""
    sims = queries @ vectors.T
    top = np.argpartition(-sims, K, axis=1)[:, :K]
    order = np.argsort(-np.take_along_axis(sims, top, axis=1), axis=1)
    return np.take_along_axis(top, order, axis=1)


def recall(found: np.ndarray, exact: np.ndarray) -> float:
    hits = sum(len(set(f.tolist()) & set(e.tolist())) for f, e in zip(found, exact))
    return round(hits / exact.size, 4)


def measure_queries(search: SearchFn, batches: list[np.ndarray], singles: np.ndarray,
                    exact_batches: list[np.ndarray]) -> dict:
    search(batches[0])  # warm up
    batch_ms, found = [], []
    for q in batches:
        t = time.perf_counter()
        found.append(search(q))
        batch_ms.append((time.perf_counter() - t) * 1000)
    single_ms = []
    for q in singles:
        t = time.perf_counter()
        search(q[None, :])
        single_ms.append((time.perf_counter() - t) * 1000)
    return {"batch32_p50_ms": round(float(np.percentile(batch_ms, 50)), 2),
            "batch32_p99_ms": round(float(np.percentile(batch_ms, 99)), 2),
            "single_p50_ms": round(float(np.percentile(single_ms, 50)), 2),
            "single_p99_ms": round(float(np.percentile(single_ms, 99)), 2),
            "recall@10": recall(np.concatenate(found), np.concatenate(exact_batches))}


def run_ours(vectors: np.ndarray, workdir: Path, nprobe: int, batch: int,
             inline_retrain: bool = False) -> tuple[dict, SearchFn]:
    from sgalign_client.fragment import Box, Fragment, Node
    from sgalign_server.index import FaissIndex
    from sgalign_server.store import Store

    path = workdir / "ours"
    store = Store.open(Store.sqlite_url(path))
    index = FaissIndex(DIM, exact_max=50_000, nprobe=nprobe, model_version="bench-v1", threads=1,
                       background_retrain=not inline_retrain)
    per_call = max(1, batch // FRAGMENT_NODES)
    node_ids: list[int] = []
    pending: list = []
    t = time.perf_counter()
    for i, start in enumerate(range(0, len(vectors), FRAGMENT_NODES)):
        chunk = vectors[start:start + FRAGMENT_NODES]
        nodes = tuple(Node(id=f"n{j}", box=Box(center=[j, 0.0, 0.0], size=[1.0, 1.0, 1.0])) for j in range(len(chunk)))
        frag = Fragment(nodes=nodes, map_id="bench", session=f"robot{i % 4}", key=f"f{i}")
        if per_call == 1:
            node_ids.extend(store.add_fragment(frag, chunk, "bench-v1", f"h{i}").node_ids)
            index.sync(store)
            continue
        pending.append((frag, chunk, f"h{i}"))
        if len(pending) == per_call or start + FRAGMENT_NODES >= len(vectors):
            for stored in store.add_fragments(pending, "bench-v1"):  # committed on return
                node_ids.extend(stored.node_ids)
            pending.clear()
            index.sync(store)
    seconds = time.perf_counter() - t  # durable and searchable (exact until the IVF is swapped in)
    index.wait_for_retraining()
    ready_s = time.perf_counter() - t
    ids = np.array(node_ids, dtype=np.int64)
    assert len(index) == len(vectors)
    position = np.full(int(ids.max()) + 1, -1, dtype=np.int64)
    position[ids] = np.arange(len(ids))

    t = time.perf_counter()
    index_only = FaissIndex(DIM, exact_max=50_000, nprobe=nprobe, model_version="bench-v1", background_retrain=False)
    index_only.add("bench", ids, vectors)
    index_only_s = time.perf_counter() - t
    del index_only

    def search(q: np.ndarray) -> np.ndarray:
        _, found = index.search(q, K, map_ids=["bench"])
        return np.where(found >= 0, position[np.maximum(found, 0)], -1)

    result = {"insert_s": round(seconds, 2), "insert_vectors_per_s": round(len(vectors) / seconds),
              "batch": per_call * FRAGMENT_NODES, "fragments_per_transaction": per_call,
              "ivf_ready_s": round(ready_s, 2), "ivf_ready_vectors_per_s": round(len(vectors) / ready_s),
              "index_only_add_s": round(index_only_s, 2),
              "index_only_vectors_per_s": round(len(vectors) / index_only_s),
              "index": f"{index.kind('bench')} nlist {index._shards['bench'].nlist}",
              "disk_bytes": dir_bytes(path)}
    search.index = index  # type: ignore[attr-defined] - main() times it at each nprobe
    return result, search


def run_chroma(vectors: np.ndarray, workdir: Path, batch: int, ef: int | None) -> tuple[dict, SearchFn]:
    import chromadb

    path = workdir / "chroma"
    client = chromadb.PersistentClient(path=str(path))
    metadata = {"hnsw:space": "cosine", **({"hnsw:search_ef": ef} if ef else {})}
    collection = client.create_collection("bench", metadata=metadata, embedding_function=None)
    batch = min(batch, client.get_max_batch_size())
    t = time.perf_counter()
    for start in range(0, len(vectors), batch):
        chunk = vectors[start:start + batch]
        collection.add(ids=[str(i) for i in range(start, start + len(chunk))], embeddings=chunk)
    seconds = time.perf_counter() - t
    assert collection.count() == len(vectors)

    def search(q: np.ndarray) -> np.ndarray:
        res = collection.query(query_embeddings=q, n_results=K, include=[])
        return np.array([[int(i) for i in row] + [-1] * (K - len(row)) for row in res["ids"]], dtype=np.int64)

    result = {"insert_s": round(seconds, 2), "insert_vectors_per_s": round(len(vectors) / seconds),
              "batch": batch, "index": f"hnsw cosine (search_ef {ef or 'default'})", "chromadb": chromadb.__version__}
    return result, search


def run_milvus(vectors: np.ndarray, workdir: Path, batch: int) -> tuple[dict, SearchFn]:
    import pymilvus
    from pymilvus import DataType, MilvusClient

    path = workdir / "milvus"
    path.mkdir()
    client = MilvusClient(uri=str(path / "bench.db"))
    schema = client.create_schema(auto_id=False)
    schema.add_field("id", DataType.INT64, is_primary=True)
    schema.add_field("vector", DataType.FLOAT_VECTOR, dim=DIM)
    params = client.prepare_index_params()
    params.add_index(field_name="vector", index_type="FLAT", metric_type="IP")
    client.create_collection("bench", schema=schema, index_params=params, consistency_level="Strong")
    t = time.perf_counter()
    for start in range(0, len(vectors), batch):
        chunk = vectors[start:start + batch]
        client.insert("bench", [{"id": start + j, "vector": v} for j, v in enumerate(chunk.tolist())])
    client.flush("bench")
    seconds = time.perf_counter() - t

    def search(q: np.ndarray) -> np.ndarray:
        hits = client.search("bench", data=q.tolist(), limit=K, anns_field="vector",
                             search_params={"metric_type": "IP"}, output_fields=[])
        return np.array([[int(h["id"]) for h in row] + [-1] * (K - len(row)) for row in hits], dtype=np.int64)

    result = {"insert_s": round(seconds, 2), "insert_vectors_per_s": round(len(vectors) / seconds),
              "batch": batch, "index": "FLAT IP", "pymilvus": pymilvus.__version__}
    return result, search


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100_000, help="stored vectors")
    parser.add_argument("--systems", nargs="+", choices=["ours", "chroma", "milvus"], default=["ours", "chroma", "milvus"])
    parser.add_argument("--batches", type=int, default=20, help="32-query batches per system")
    parser.add_argument("--singles", type=int, default=100, help="single queries per system")
    parser.add_argument("--batch", type=int, default=1000, help="insert batch of Chroma and Milvus")
    parser.add_argument("--nprobe", type=int, nargs="+", default=[16], help="our IVF nprobe(s) to time")
    parser.add_argument("--threads", type=int, default=1, help="FAISS OpenMP threads (the server runs 1)")
    parser.add_argument("--inline-retrain", action="store_true",
                        help="ours: train the IVF inside the insert (under the write lock) instead of in the background")
    parser.add_argument("--chroma-ef", type=int, default=None, help="Chroma hnsw:search_ef (default: Chroma's)")
    parser.add_argument("--milvus-batches", type=int, default=None, help="fewer 32-query batches for Milvus Lite")
    parser.add_argument("--milvus-singles", type=int, default=None, help="fewer single queries for Milvus Lite")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    import faiss

    faiss.omp_set_num_threads(args.threads)
    rng = np.random.default_rng(args.n)
    vectors, objects = make_data(args.n, DIM, rng)
    batches = [make_queries(objects, rng, BATCH_QUERIES) for _ in range(args.batches)]
    singles = make_queries(objects, rng, args.singles)
    exact = [exact_top_k(vectors, q) for q in batches]
    runners = {"ours": lambda w: run_ours(vectors, w, args.nprobe[0], args.batch, args.inline_retrain),
               "chroma": lambda w: run_chroma(vectors, w, args.batch, args.chroma_ef),
               "milvus": lambda w: run_milvus(vectors, w, args.batch)}
    results = {}
    for name in args.systems:
        with tempfile.TemporaryDirectory(prefix=f"sgalign-vs-{name}-") as tmp:
            res, search = runners[name](Path(tmp))
            res["load_average_1m_after_insert"] = round(os.getloadavg()[0], 2)
            res.setdefault("disk_bytes", dir_bytes(Path(tmp)))
            if name == "ours":
                for nprobe in args.nprobe:
                    search.index.nprobe = nprobe  # type: ignore[attr-defined]
                    res[f"nprobe{nprobe}"] = measure_queries(search, batches, singles, exact)
            elif name == "milvus" and (args.milvus_batches or args.milvus_singles):
                nb = args.milvus_batches or len(batches)
                res["queries_capped"] = {"batches": nb, "singles": args.milvus_singles or len(singles)}
                res.update(measure_queries(search, batches[:nb], singles[:args.milvus_singles or len(singles)],
                                           exact[:nb]))
            else:
                res.update(measure_queries(search, batches, singles, exact))
            res["load_average_1m"] = round(os.getloadavg()[0], 2)
            del search
        results[name] = res
        print(json.dumps({"system": name, "n": args.n, **res}), flush=True)
    meta = {"n": args.n, "dim": DIM, "machine": f"{platform.machine()}, {os.cpu_count()} cpus",
            "python": platform.python_version(), "faiss_threads": args.threads, "argv": sys.argv[1:]}
    if args.json:
        args.json.write_text(json.dumps({"meta": meta, "results": results}, indent=2))


if __name__ == "__main__":
    main()
