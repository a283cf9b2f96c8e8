"""Crash-restart cycles: concurrent clients upload keyed fragments to `sgalign-server serve`
running as its own process; the process is SIGKILLed mid-ingest and restarted on the same data.

After each restart it checks that every acknowledged fragment is stored with its content hash
and embeddings, that no fragment is half-written (nodes, edges, embeddings and change row all
present), that the index (its snapshot after a graceful stop) holds exactly the store's rows,
that MatchNodes answers as a server whose index was rebuilt from scratch, and that the fused
maps (clusters and every fragment's pose, GetUnifiedGraph) are the same after a second, graceful
restart (the merge state is rebuilt from the store's merge records both times). Odd cycles also
delete the index snapshot before the restart (a lost snapshot: rebuilt from the store).

    .venv/bin/python benchmarks/crash_cycles.py --cycles 20 [--clients 8] [--db URL] [--json FILE]

Without --db it runs on SQLite in a temporary folder; ``--db postgres`` makes a temporary
database on the local PostgreSQL. The suite's short version is tests/e2e/test_crash.py.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import grpc
import numpy as np

from sgalign_client.client import MapClient, RetryPolicy
from sgalign_server.serve_process import ServeProcess
from sgalign_server.workload import synthetic_fragment

MAPS = ("crash-a", "crash-b")


@dataclass
class CycleReport:
    cycle: int
    acknowledged: int  # acknowledged uploads so far (all cycles)
    lost: int  # acknowledged but missing or different after the restart
    half_written: int  # stored fragments missing nodes, embeddings or their change row
    index_mismatch: int  # maps whose index rows differ from the store's
    match_mismatch: int  # query fragments whose MatchNodes differ from a clean rebuild's
    graph_mismatch: int  # maps whose fused graph (clusters, poses) differs after a graceful restart
    acked_in_cycle: int
    snapshot_lost: bool
    recover_s: float


@dataclass
class Ingest:
    """Client ``c`` uploads fragment keys ``c{c}-{i}`` for i = next[c], next[c] + 1, ..."""

    clients: int
    next: list[int] = field(default_factory=list)
    acked: dict[str, tuple[str, str]] = field(default_factory=dict)  # key -> (fragment id, content hash)
    errors: list[str] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        self.next = [0] * self.clients

    def fragment(self, c: int, i: int):  # noqa: ANN201
        return synthetic_fragment(c * 100_000 + i, map_id=MAPS[c % len(MAPS)], session=f"robot{c}", key=f"c{c}-{i}")

    def run(self, target: str, stop: threading.Event) -> list[threading.Thread]:
        def worker(c: int) -> None:
            client = MapClient(target, timeout=10, retry=RetryPolicy(attempts=1))
            try:
                while not stop.is_set():
                    i = self.next[c]
                    frag = self.fragment(c, i)  # the last unacknowledged key is retried first
                    try:
                        reply = client.upload(frag)
                    except grpc.RpcError as e:
                        if e.code() not in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED,
                                            grpc.StatusCode.CANCELLED):
                            with self.lock:
                                self.errors.append(f"{frag.key}: {e.code().name}: {e.details()}")
                        return  # the server is gone
                    with self.lock:
                        self.acked[frag.key] = (reply.fragment.fragment_id, reply.fragment.content_hash)
                    self.next[c] = i + 1
            finally:
                client.close()

        threads = [threading.Thread(target=worker, args=(c,), daemon=True) for c in range(self.clients)]
        for t in threads:
            t.start()
        return threads


def store_check(db_url: str, acked: dict[str, tuple[str, str]]) -> tuple[int, int, str]:
    """(lost, half_written, model version) by reading the store directly."""
    from sqlalchemy import func, select
    from sqlalchemy.orm import Session

    from sgalign_server.store.models import ChangeRow, EdgeRow, EmbeddingRow, FragmentRow, NodeRow
    from sgalign_server.store.repository import Store

    store = Store.open(db_url)
    try:
        versions = store.model_versions()
        version = next(iter(versions), "")
        lost = 0
        by_key = {(f.map_id, f.key): f for f in store.list_fragments()}
        for key, (fid, digest) in acked.items():
            c = int(key[1:].split("-")[0])
            f = by_key.get((MAPS[c % len(MAPS)], key))
            if f is None or str(f.fragment_id) != fid or f.content_hash != digest:
                lost += 1
                continue
            ids, vecs = store.fragment_embeddings(f.fragment_id, version)
            if vecs.shape[0] != len(f.node_ids) or list(ids) != list(f.node_ids):
                lost += 1
        half = 0
        with Session(store.engine) as s:
            nodes = dict(s.execute(select(NodeRow.fragment_id, func.count()).group_by(NodeRow.fragment_id)).all())
            edges = dict(s.execute(select(EdgeRow.fragment_id, func.count()).group_by(EdgeRow.fragment_id)).all())
            embs = {fid: n for fid, n in s.execute(select(EmbeddingRow.fragment_id, EmbeddingRow.num_nodes))}
            adds = {fid for (fid,) in s.execute(select(ChangeRow.fragment_id).where(ChangeRow.kind == "add"))}
            for f in s.scalars(select(FragmentRow)):
                if (nodes.get(f.id, 0) != f.num_nodes or edges.get(f.id, 0) != f.num_edges
                        or embs.get(f.id) != f.num_nodes or f.id not in adds or f.seq <= 0):
                    half += 1
            orphans = set(nodes) - {f for (f,) in s.execute(select(FragmentRow.id))}
            half += len(orphans)
        return lost, half, version
    finally:
        store.close()


def index_mismatches(db_url: str, snapshot: Path, version: str) -> int:
    """Maps whose snapshot rows (ids and vectors) differ from the store's embeddings."""
    from sgalign_server.index.faiss_index import FaissIndex
    from sgalign_server.store.repository import Store

    index = FaissIndex.load(snapshot)
    store = Store.open(db_url)
    try:
        expected: dict[str, tuple[list[np.ndarray], list[np.ndarray]]] = {}
        for ids, vecs, maps in store.iter_embeddings(version):
            for m in np.unique(maps):
                part = expected.setdefault(str(m), ([], []))
                part[0].append(ids[maps == m])
                part[1].append(vecs[maps == m])
        if index.applied_seq != store.last_seq():
            return len(expected) or 1
    finally:
        store.close()
    bad = 0
    for m in sorted(set(expected) | set(index.map_ids())):
        ids, vecs = index.contents(m)
        if m not in expected:
            bad += 1
            continue
        want_ids = np.concatenate(expected[m][0])
        order = np.argsort(want_ids)
        want = np.concatenate(expected[m][1])[order]
        want /= np.maximum(np.linalg.norm(want, axis=1, keepdims=True), 1e-12)
        if not np.array_equal(ids, want_ids[order]) or not np.allclose(vecs, want, atol=1e-5):
            bad += 1
    return bad


def match_rows(target: str, fragment_ids: list[str]) -> list:
    with MapClient(target, timeout=20) as client:
        out = []
        for fid in fragment_ids:
            reply = client.match(fid, top_k=5)
            out.append([(r.node_key, _canonical([(round(m.similarity, 5), m.node_id, m.fragment_id) for m in r.matches]))
                        for r in reply.nodes])
        return out


def graph_rows(target: str) -> list:
    """Per map: its clusters (member node ids) and every fragment's pose (component, frame flag,
    transform to 1e-9 m), as comparable values; every stored fragment must have a pose."""
    out = []
    with MapClient(target, timeout=120) as client:
        for map_id in MAPS:
            stored = {f.fragment_id for f in client.list_fragments(map_id=map_id)}
            if not stored:
                out.append(None)
                continue
            g = client.unified_graph(map_id)
            poses = sorted((p.fragment_id, p.component, p.in_map_frame, tuple(round(x, 9) for x in p.transform.matrix))
                           for p in g.poses)
            if {p[0] for p in poses} != stored:
                raise RuntimeError(f"map {map_id}: poses of {len(poses)} fragments, {len(stored)} stored")
            out.append((sorted(tuple(sorted(m.node_id for m in n.members)) for n in g.nodes), poses))
    return out


def _canonical(matches: list[tuple[float, int, str]]) -> list:
    """Matches in (similarity desc, node id) order. Exactly tied similarities come back in index
    insertion order, which differs between a replayed and a rebuilt index, so ties are ordered
    by id, and ties at the cut-off (the last similarity) keep their similarity only."""
    if not matches:
        return []
    last = min(sim for sim, _, _ in matches)
    return [(sim, None, None) if sim == last else (sim, nid, fid)
            for sim, nid, fid in sorted(matches, key=lambda m: (-m[0], m[1]))]


def run_cycles(work: Path, db: str, cycles: int, clients: int = 8, *, ingest_s: tuple[float, float] = (0.6, 1.4),
               seed: int = 0, log=print) -> list[CycleReport]:  # noqa: ANN001
    """Run ``cycles`` crash-restart cycles in folder ``work`` (``db`` "" = SQLite there)."""
    rng = np.random.default_rng(seed)
    data_dir = work / "data"
    snapshot = data_dir / "index.faiss"
    db_url = db or f"sqlite:///{(data_dir / 'sgalign.db').resolve()}"
    ingest = Ingest(clients)
    reports = []
    for cycle in range(cycles):
        server = ServeProcess(data_dir, db, log_path=work / "serve.log").start()
        before = len(ingest.acked)
        stop = threading.Event()
        threads = ingest.run(server.target, stop)
        give_up = time.monotonic() + 60
        while len(ingest.acked) == before:  # the kill comes a random time after the cycle's first ack
            if time.monotonic() > give_up or not any(t.is_alive() for t in threads):
                server.kill()
                raise RuntimeError(f"no upload acknowledged in cycle {cycle}: {ingest.errors[:3]}")
            time.sleep(0.01)
        time.sleep(float(rng.uniform(*ingest_s)))
        server.kill()  # SIGKILL mid-ingest
        stop.set()
        for t in threads:
            t.join(15)
        snapshot_lost = cycle % 2 == 1
        if snapshot_lost:
            snapshot.unlink(missing_ok=True)
        start = time.perf_counter()
        recovered = ServeProcess(data_dir, db, log_path=work / "serve.log").start()
        recover_s = time.perf_counter() - start
        lost, half, version = store_check(db_url, dict(ingest.acked))
        with MapClient(recovered.target, timeout=20) as client:  # the server sees them all too
            listed = {(f.key, f.fragment_id, f.content_hash) for f in client.list_fragments()}
        lost = max(lost, sum((k, fid, h) not in listed for k, (fid, h) in ingest.acked.items()))
        sample = sorted({fid for fid, _ in ingest.acked.values()}, key=int)[-6:]
        recovered_rows = match_rows(recovered.target, sample)
        recovered_graphs = graph_rows(recovered.target)
        recovered.stop()  # graceful: the recovered index is saved as the snapshot
        bad_index = index_mismatches(db_url, snapshot, version)
        shutil.move(snapshot, snapshot.with_suffix(".recovered"))
        clean = ServeProcess(data_dir, db, log_path=work / "serve.log").start()  # no snapshot: clean rebuild
        clean_rows = match_rows(clean.target, sample)
        clean_graphs = graph_rows(clean.target)
        clean.stop()
        bad_graph = sum(a != b for a, b in zip(recovered_graphs, clean_graphs))
        bad_match = sum(a != b for a, b in zip(recovered_rows, clean_rows))
        for a, b in zip(recovered_rows, clean_rows):
            if a != b:
                log(json.dumps({"cycle": cycle, "match_differs": {"recovered": a, "clean": b}}))
                break
        report = CycleReport(cycle, len(ingest.acked), lost, half, bad_index, bad_match, bad_graph,
                             len(ingest.acked) - before, snapshot_lost, round(recover_s, 2))
        reports.append(report)
        log(json.dumps(asdict(report)))
    if ingest.errors:
        raise RuntimeError(f"unexpected upload errors: {ingest.errors[:5]}")
    return reports


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=20)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--db", default="", help="a database URL, 'postgres' for a temporary local database, "
                    "or empty for SQLite")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="sgalign-crash-") as tmp, contextlib.ExitStack() as stack:
        db = args.db
        if db == "postgres":
            from sgalign_server.store.testing import temporary_postgres_database

            db = stack.enter_context(temporary_postgres_database(prefix="sgalign_crash"))
        start = time.perf_counter()
        reports = run_cycles(Path(tmp), db, args.cycles, args.clients)
        summary = {
            "backend": "postgresql" if db else "sqlite", "cycles": len(reports), "clients": args.clients,
            "acknowledged": reports[-1].acknowledged, "lost": sum(r.lost for r in reports),
            "half_written": sum(r.half_written for r in reports),
            "index_mismatch": sum(r.index_mismatch for r in reports),
            "match_mismatch": sum(r.match_mismatch for r in reports),
            "graph_mismatch": sum(r.graph_mismatch for r in reports),
            "recover_s_max": max(r.recover_s for r in reports), "wall_s": round(time.perf_counter() - start, 1),
        }
    print(json.dumps(summary))
    if args.json:
        Path(args.json).write_text(json.dumps({"summary": summary, "cycles": [asdict(r) for r in reports]}, indent=1))
    return 0 if (summary["lost"] == summary["half_written"] == summary["index_mismatch"] == summary["match_mismatch"]
                 == summary["graph_mismatch"] == 0) else 1


if __name__ == "__main__":
    sys.exit(main())
