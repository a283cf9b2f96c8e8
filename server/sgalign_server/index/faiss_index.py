"""The FAISS vector index: one shard per map (maps are the tenancy unit, so a search only ever
touches the maps it is scoped to), a snapshot carrying the last sequence number applied, and
catch-up from the store's change log.

Concurrency: searches hold the read side of a readers-writer lock and run in parallel (FAISS
releases the GIL while searching); add/remove/rebuild hold the write side. ``sync`` is further
serialised by its own lock so two callers never replay the same changes at once.

Retraining (exact -> IVF above ``exact_max``, or an IVF grown 4x since it was trained) runs in a
background thread by default: the shard's vectors are copied under the write lock, the new IVF
is trained and filled without any lock while the old shard keeps serving (and taking writes,
which are also journaled), then the journal is replayed into the new shard and it is swapped in
under the write lock. Training a 1M-vector map takes minutes; done inline it would block every
search and upload of the process for that long.

Threads: OpenMP's thread count is a per-thread setting (``omp_set_num_threads`` in the main thread
leaves every other thread at the process default, all cores), so each search sets it in the
thread that runs it: ``threads`` while other searches are in flight, ``idle_threads`` when it is
the only one (a lone 30-query search on a quiet machine may use both cores; concurrent ones
never oversubscribe them).

The store is the truth: anything wrong with a snapshot (missing, corrupted, another model
version or dimension, another database, ahead of the store) means a rebuild from the store.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import faiss
import numpy as np

from sgalign_server.index.arguments import checked_vectors, node_ids as node_ids_of, search_arguments

from sgalign_server.index.rwlock import ReadWriteLock
from sgalign_server.index.shard import Shard
from sgalign_server.index.snapshot import SnapshotError, open_snapshot, write_snapshot

if TYPE_CHECKING:
    from sgalign_server.store.repository import Store

log = logging.getLogger(__name__)

SNAPSHOT_FORMAT = "sgalign.faiss/2"
#: Exact searches of at least this many queries compute their inner products as one BLAS matrix
#: product. FAISS's own switch (``distance_compute_blas_threshold``, 128,000 in 1.16, compared with
#: queries x D) sends every search of fewer than 250 queries of 512 dimensions through its
#: one-query-at-a-time scan: a 30-node query 6x slower on one thread (docs/BENCHMARKS.md, Index).
BLAS_MIN_QUERIES = 4
_REPLAY_BATCH = 20_000  # consecutive adds to one map applied together during a replay


def _normalised(vectors: np.ndarray, dim: int, what: str) -> np.ndarray:
    """float32 C-contiguous (n, dim) copy with unit rows (zero rows stay zero)."""
    arr = checked_vectors(vectors, dim, what)
    faiss.normalize_L2(arr)
    return arr


def use_blas_from(queries: int, dim: int) -> None:
    """Make FAISS's exact search use BLAS for ``queries`` or more queries of ``dim`` dimensions
    (a process-wide FAISS setting; only ever lowered here, never raised)."""
    threshold = max(1, int(queries) * int(dim))
    if faiss.cvar.distance_compute_blas_threshold > threshold:
        faiss.cvar.distance_compute_blas_threshold = threshold


class FaissIndex:
    """Args:
        dim: embedding size D.
        exact_max: a map's shard is exact up to this many vectors, IVF above.
        nlist: IVF lists; None = ~4 sqrt(n) of the shard when it is (re)trained.
        nprobe: IVF lists probed per query.
        model_version: the encoder version whose embeddings this index holds.
        threads: OpenMP threads per search while other searches run; None = the constructing
            thread's current setting (``faiss.omp_set_num_threads`` before building the index).
        idle_threads: threads for a search that runs alone; None = ``threads``.
        background_retrain: retrain in a background thread (False: inline, under the write lock).
    """

    def __init__(self, dim: int, *, exact_max: int = 50_000, nlist: int | None = None, nprobe: int = 16,
                 model_version: str = "", threads: int | None = None, idle_threads: int | None = None,
                 background_retrain: bool = True):
        if dim <= 0:
            raise ValueError(f"dim: must be positive, got {dim}")
        self.threads = max(1, int(threads if threads is not None else faiss.omp_get_max_threads()))
        self.idle_threads = max(1, int(idle_threads)) if idle_threads is not None else self.threads
        self._in_flight = 0
        self._count_lock = threading.Lock()
        self.dim = int(dim)
        self.exact_max = int(exact_max)
        self.nlist = nlist
        self.nprobe = int(nprobe)
        self.model_version = model_version
        self.applied_seq = 0
        self.store_id = ""  # the store this index mirrors ("" until it syncs with one)
        self._shards: dict[str, Shard] = {}
        self._lock = ReadWriteLock()
        self._sync_lock = threading.Lock()
        self.background_retrain = bool(background_retrain)
        self._journals: dict[str, list] = {}  # map id -> writes made while its retrain runs
        self._retrains: dict[str, threading.Thread] = {}
        self._before_swap = None  # tests: called by a retrain thread before it takes the write lock
        use_blas_from(BLAS_MIN_QUERIES, self.dim)

    # -- writes ------------------------------------------------------------------------------
    def add(self, map_id: str, node_ids: np.ndarray, vectors: np.ndarray) -> None:
        """Insert or replace vectors float32 (n, dim) under ids int64 (n,) in ``map_id``."""
        vecs = _normalised(vectors, self.dim, "vectors")
        ids = node_ids_of(node_ids, len(vecs))
        if not len(ids):
            return
        with self._lock.write():
            shard = self._shards.setdefault(map_id, Shard(self.dim))
            shard.add(ids, vecs, exact_max=self.exact_max, nlist=self.nlist, retrain=not self.background_retrain)
            if map_id in self._journals:
                self._journals[map_id].append(("add", ids, vecs))
            elif self.background_retrain and shard.needs_retrain(self.exact_max):
                self._start_retrain(map_id, shard)

    def remove(self, map_id: str, node_ids: np.ndarray) -> None:
        """Remove ids from ``map_id`` (absent ids are ignored)."""
        ids = node_ids_of(node_ids)
        with self._lock.write():
            shard = self._shards.get(map_id)
            if shard is None:
                return
            shard.remove(ids)
            if map_id in self._journals:
                self._journals[map_id].append(("remove", ids, None))
            if not shard.ntotal:
                del self._shards[map_id]

    # -- background retraining ---------------------------------------------------------------
    def _start_retrain(self, map_id: str, shard: Shard) -> None:
        """Under the write lock: copy the shard's vectors, start the journal, start the thread."""
        ids, vecs = shard.contents()
        journal: list = []
        self._journals[map_id] = journal
        thread = threading.Thread(target=self._retrain, args=(map_id, shard, ids, vecs, journal),
                                  name=f"index-retrain-{map_id}", daemon=True)
        self._retrains[map_id] = thread
        thread.start()

    def _retrain(self, map_id: str, shard: Shard, ids: np.ndarray, vecs: np.ndarray, journal: list) -> None:
        start = time.perf_counter()
        fresh = None
        try:
            faiss.omp_set_num_threads(self.threads)  # this thread only: leave the other cores to requests
            fresh = Shard(self.dim)
            fresh.build(ids, vecs, exact_max=self.exact_max, nlist=self.nlist)
            del ids, vecs
            if self._before_swap is not None:
                self._before_swap()
        except Exception:  # noqa: BLE001 - logged; the old shard keeps serving, the next add retries
            log.exception("background retrain of map %r failed", map_id)
            fresh = None
        with self._lock.write():
            if self._journals.get(map_id) is journal:
                del self._journals[map_id]
                self._retrains.pop(map_id, None)
            if fresh is None or self._shards.get(map_id) is not shard:
                return  # failed, or the map was emptied or the index rebuilt meanwhile
            for op, op_ids, op_vecs in journal:
                if op == "add":
                    fresh.add(op_ids, op_vecs, exact_max=self.exact_max, nlist=self.nlist, retrain=False)
                else:
                    fresh.remove(op_ids)
            fresh.max_id = max(fresh.max_id, shard.max_id)
            self._shards[map_id] = fresh
            log.info("map %r retrained in the background: %s, %d vectors (%d writes replayed), %.1f s", map_id,
                     f"IVF{fresh.nlist}" if fresh.trained_on else "exact", fresh.ntotal, len(journal),
                     time.perf_counter() - start)

    def wait_for_retraining(self, timeout: float | None = None) -> bool:
        """Wait until no background retrain runs (one that starts meanwhile is waited for too);
        False when ``timeout`` seconds passed first."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            with self._lock.read():
                threads = list(self._retrains.values())
            if not threads:
                return True
            for thread in threads:
                thread.join(None if deadline is None else max(0.0, deadline - time.monotonic()))
                if thread.is_alive():
                    return False

    def retraining(self) -> list[str]:
        """Maps whose background retrain is running."""
        with self._lock.read():
            return sorted(self._journals)

    # -- reads -------------------------------------------------------------------------------
    def search(self, queries: np.ndarray, k: int, *, map_ids: Sequence[str],
               allowed_ids: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Top ``k`` by cosine over ``map_ids`` (and ``allowed_ids`` int64 when given).

        Returns (sims float32 (Q, k), ids int64 (Q, k)), best first; empty slots are id -1 with
        similarity -inf.
        """
        q, allowed, out_sims, out_ids, empty = search_arguments(queries, k, map_ids, allowed_ids, self.dim, _normalised)
        if empty:
            return out_sims, out_ids
        parts: list[tuple[np.ndarray, np.ndarray]] = []
        with self._count_lock:
            self._in_flight += 1
            alone = self._in_flight == 1
        try:
            faiss.omp_set_num_threads(self.idle_threads if alone else self.threads)  # this thread only
            with self._lock.read():
                for map_id in sorted(set(map_ids)):
                    shard = self._shards.get(map_id)
                    if shard is not None and shard.ntotal:
                        parts.append(shard.search(q, min(k, shard.ntotal), self.nprobe, allowed))
        finally:
            with self._count_lock:
                self._in_flight -= 1
        if not parts:
            return out_sims, out_ids
        if len(parts) == 1:  # one map (the usual scope): no merge
            sims, ids = parts[0]
            width = sims.shape[1]
            out_sims[:, :width] = sims
            out_ids[:, :width] = ids
            out_ids[~np.isfinite(out_sims)] = -1
            out_sims[out_ids < 0] = -np.inf
            return out_sims, out_ids
        sims = np.concatenate([p[0] for p in parts], axis=1)
        ids = np.concatenate([p[1] for p in parts], axis=1)
        sims[ids < 0] = -np.inf
        order = np.argsort(-sims, axis=1, kind="stable")[:, :k]  # (Q, min(k, total))
        width = order.shape[1]
        out_sims[:, :width] = np.take_along_axis(sims, order, axis=1)
        out_ids[:, :width] = np.take_along_axis(ids, order, axis=1)
        out_ids[~np.isfinite(out_sims)] = -1
        return out_sims, out_ids

    def __len__(self) -> int:
        with self._lock.read():
            return sum(s.ntotal for s in self._shards.values())

    def count(self, map_id: str) -> int:
        with self._lock.read():
            shard = self._shards.get(map_id)
            return shard.ntotal if shard is not None else 0

    def map_ids(self) -> list[str]:
        with self._lock.read():
            return sorted(self._shards)

    def kind(self, map_id: str) -> str:
        """"exact", "ivf" or "absent" for a map's shard."""
        with self._lock.read():
            shard = self._shards.get(map_id)
            return shard.kind if shard is not None else "absent"

    def contents(self, map_id: str) -> tuple[np.ndarray, np.ndarray]:
        """(ids int64 (n,) sorted, vectors float32 (n, dim)) of one map (for checks and tests)."""
        with self._lock.read():
            shard = self._shards.get(map_id)
            if shard is None:
                return np.zeros(0, np.int64), np.zeros((0, self.dim), np.float32)
            ids, vecs = shard.contents()
        order = np.argsort(ids)
        return ids[order], vecs[order]

    # -- the store ---------------------------------------------------------------------------
    def sync(self, store: "Store") -> int:
        """Apply the store's changes after ``applied_seq`` (up to its current last seq)."""
        with self._sync_lock:
            target = store.last_seq()  # a safe watermark: everything up to it is committed
            applied = 0
            pending: tuple[str, list[np.ndarray], list[np.ndarray]] | None = None

            def flush() -> None:
                nonlocal pending
                if pending is not None:
                    self.add(pending[0], np.concatenate(pending[1]), np.concatenate(pending[2]))
                    pending = None

            for change in store.changes_since(self.applied_seq, self.model_version, upto=target):
                if change.kind == "add":
                    if pending is not None and (pending[0] != change.map_id or len(pending[1]) >= _REPLAY_BATCH):
                        flush()
                    if pending is None:
                        pending = (change.map_id, [], [])
                    pending[1].append(change.node_ids)
                    pending[2].append(change.vectors)
                else:
                    flush()
                    self.remove(change.map_id, change.node_ids)
                applied += 1
            flush()
            self.applied_seq = max(self.applied_seq, target)
            self.store_id = store.store_id
            return applied

    def sync_own(self, store: "Store", seq: int, map_id: str, node_ids: np.ndarray, vectors: np.ndarray,
                 model_version: str) -> int:
        """:meth:`sync` after the caller's own add (change ``seq``, its vectors in hand): when every
        change before it is applied and it is the next, its vectors go in with no read of the
        store; when a sync (another upload's) applied it already, nothing is done; else a
        :meth:`sync`. Either way the index holds every change up to ``seq`` on return."""
        with self._sync_lock:
            if self.store_id == store.store_id and model_version == self.model_version:
                if self.applied_seq >= seq:
                    return 0
                if self.applied_seq == seq - 1:
                    self.add(map_id, node_ids, vectors)
                    self.applied_seq = seq
                    return 1
        return self.sync(store)

    def rebuild(self, store: "Store") -> None:
        """Replace everything with the store's embeddings of ``model_version``, then catch up."""
        with self._sync_lock:
            start = time.perf_counter()
            target = store.last_seq()
            per_map: dict[str, tuple[list[np.ndarray], list[np.ndarray]]] = {}
            for ids, vecs, maps in store.iter_embeddings(self.model_version):
                for map_id in np.unique(maps):
                    mask = maps == map_id
                    bucket = per_map.setdefault(str(map_id), ([], []))
                    bucket[0].append(ids[mask])
                    bucket[1].append(_normalised(vecs[mask], self.dim, "stored vectors"))
            shards: dict[str, Shard] = {}
            for map_id, (id_parts, vec_parts) in sorted(per_map.items()):
                shard = Shard(self.dim)
                shard.build(np.concatenate(id_parts), np.concatenate(vec_parts), exact_max=self.exact_max,
                            nlist=self.nlist)
                shards[map_id] = shard
            with self._lock.write():
                self._shards = shards
                self.applied_seq = target
                self.store_id = store.store_id
            log.info("index rebuilt from the store: %d vectors in %d maps, model %r, seq %d, %.2f s",
                     sum(s.ntotal for s in shards.values()), len(shards), self.model_version, target,
                     time.perf_counter() - start)
        self.sync(store)  # writes committed while reading (replaying them again is harmless)

    # -- snapshots ---------------------------------------------------------------------------
    def save(self, path: str | Path) -> None:
        """Write a snapshot (atomic: the old file stays intact until the new one is complete)."""
        with self._lock.read():
            names = sorted(self._shards)
            shards = [self._shards[m] for m in names]
            header = {
                "format": SNAPSHOT_FORMAT, "dim": self.dim, "model_version": self.model_version,
                "applied_seq": self.applied_seq, "store_id": self.store_id, "exact_max": self.exact_max,
                "nlist": self.nlist, "nprobe": self.nprobe,
                "shards": [{"map_id": m, "trained_on": s.trained_on, "max_id": s.max_id, "ntotal": s.ntotal,
                            "codes_range": None if s.codes_range is None else s.codes_range.tolist()}
                           for m, s in zip(names, shards)],
            }
            write_snapshot(path, header, [s.write_to for s in shards])  # under the read lock: consistent

    @classmethod
    def load(cls, path: str | Path) -> "FaissIndex":
        """Read a snapshot; raises SnapshotError when it is missing, corrupted or inconsistent."""
        with open_snapshot(path) as snap:
            return cls._from_snapshot(snap)

    @classmethod
    def _from_snapshot(cls, snap) -> "FaissIndex":  # noqa: ANN001 - a snapshot.SnapshotFile
        header, path = snap.header, snap.path
        if header.get("format") != SNAPSHOT_FORMAT:
            raise SnapshotError(f"snapshot {path}: format {header.get('format')!r}, expected {SNAPSHOT_FORMAT!r}")
        try:
            index = cls(int(header["dim"]), exact_max=int(header["exact_max"]), nlist=header["nlist"],
                        nprobe=int(header["nprobe"]), model_version=str(header["model_version"]))
            index.applied_seq = int(header["applied_seq"])
            index.store_id = str(header["store_id"])
            metas = header["shards"]
            if len(metas) != len(snap.blob_sizes):
                raise ValueError(f"{len(metas)} shards listed, {len(snap.blob_sizes)} stored")
            for i, meta in enumerate(metas):
                shard = snap.read_blob(i, lambda read: Shard.read_from(  # noqa: B023 - called at once
                    index.dim, read, int(meta["trained_on"]), int(meta["max_id"]), meta.get("codes_range")))
                if shard.ntotal != int(meta["ntotal"]):
                    raise ValueError(f"shard {meta['map_id']!r} holds {shard.ntotal} vectors, header says {meta['ntotal']}")
                index._shards[str(meta["map_id"])] = shard
        except SnapshotError:
            raise
        except Exception as exc:  # noqa: BLE001 - any inconsistency means the snapshot is unusable
            raise SnapshotError(f"snapshot {path}: inconsistent ({exc.__class__.__name__}: {exc})") from exc
        return index

    @classmethod
    def open(cls, store: "Store", snapshot_path: str | Path | None, dim: int, model_version: str, *,
             save_after_rebuild: bool = True, **options) -> "FaissIndex":
        """The index for ``store``: the snapshot plus a replay of newer changes when the snapshot
        is usable, else a rebuild from the store (logged with the reason, then saved).
        ``options`` are the constructor's (exact_max, nlist, nprobe, threads, idle_threads)."""
        start = time.perf_counter()
        reason, index = None, None
        path = Path(snapshot_path) if snapshot_path is not None else None
        if path is None:
            reason = "no snapshot path configured"
        elif not path.exists():
            reason = f"no snapshot at {path}"
        else:
            try:
                index = cls.load(path)
            except SnapshotError as exc:
                reason = str(exc)
        if index is not None:
            last = store.last_seq()
            if index.dim != dim or index.model_version != model_version:
                reason = (f"snapshot {path} holds model {index.model_version!r} dim {index.dim}, "
                          f"serving model {model_version!r} dim {dim}")
            elif index.store_id and index.store_id != store.store_id:
                reason = f"snapshot {path} was made from another database"
            elif index.applied_seq > last:
                reason = f"snapshot {path} is ahead of the store (seq {index.applied_seq} > {last})"
        if reason is not None:
            log.warning("rebuilding the index from the store: %s", reason)
            index = cls(dim, model_version=model_version, **options)
            index.rebuild(store)
            if path is not None and save_after_rebuild:
                index.save(path)
            return index
        assert index is not None
        for name in ("exact_max", "nlist", "nprobe"):
            if name in options:
                setattr(index, name, options[name])
        if options.get("threads") is not None:
            index.threads = index.idle_threads = max(1, int(options["threads"]))
        if options.get("idle_threads") is not None:
            index.idle_threads = max(1, int(options["idle_threads"]))
        replayed = index.sync(store)
        if index.background_retrain:  # e.g. a snapshot of an exact shard above a lower exact_max
            with index._lock.write():
                for map_id, shard in sorted(index._shards.items()):
                    if map_id not in index._journals and shard.needs_retrain(index.exact_max):
                        index._start_retrain(map_id, shard)
        log.info("index loaded from %s and replayed %d changes to seq %d: %d vectors, %.2f s",
                 path, replayed, index.applied_seq, len(index), time.perf_counter() - start)
        return index
