"""The Milvus vector index backend (``serve --index milvus --milvus-uri ...``): the same
:class:`~sgalign_server.index.interface.VectorIndex` contract as FAISS, through ``pymilvus``, so
maps that outgrow one machine's memory live in a Milvus cluster while PostgreSQL stays the truth.

Sharding by map: one collection per map (``sgalign_m_<blake2b(map id)>``; Milvus names allow
only ``[A-Za-z0-9_]``), so a search touches only the maps in scope and a map can be dropped,
loaded or released on its own. Vectors are float32 L2-normalised, metric IP (= cosine), primary
key = the store's global node id (``upsert`` makes a replayed add harmless). Collections are
created with ``Strong`` consistency: a search sees every write acknowledged before it.

Progress: the collection ``sgalign_meta`` holds one row with the applied sequence number, store
id, model version and dim, so a restarted server replays only newer changes from the store (or
rebuilds when the model, dimension or database differ, or the index is ahead of the store).

``uri``: ``http://host:19530`` for a Milvus server or cluster (with ``token`` where it needs
one), or a file path for Milvus Lite (embedded; tests and small deployments). ``pymilvus`` and
``milvus-lite`` are the optional ``milvus`` extra, imported only when this backend is chosen.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from sgalign_server.index.arguments import checked_vectors, node_ids as node_ids_of, search_arguments

if TYPE_CHECKING:
    from sgalign_server.store.repository import Store

log = logging.getLogger(__name__)

PREFIX = "sgalign_m_"
META = "sgalign_meta"
_BATCH = 5_000  # rows per insert call
_QUERY_PAGE = 16_384  # Milvus's largest offset + limit window per query


def collection_name(map_id: str) -> str:
    return PREFIX + hashlib.blake2b(map_id.encode(), digest_size=12).hexdigest()


def _normalised(vectors: np.ndarray, dim: int, what: str) -> np.ndarray:
    arr = checked_vectors(vectors, dim, what)
    norms = np.linalg.norm(arr, axis=1, keepdims=True)
    return np.ascontiguousarray(arr / np.where(norms > 0, norms, 1), dtype=np.float32)


class MilvusIndex:
    """Args:
        uri: a Milvus server URI or a Milvus Lite file.
        dim: embedding size D.
        model_version: the encoder version whose embeddings this index holds.
        token: Milvus credentials ("user:password" or an API key), "" for none.
    """

    def __init__(self, uri: str, dim: int, *, model_version: str = "", token: str = ""):
        from pymilvus import MilvusClient

        if dim <= 0:
            raise ValueError(f"dim: must be positive, got {dim}")
        self.uri, self.dim, self.model_version = str(uri), int(dim), model_version
        self.applied_seq = 0
        self.store_id = ""
        self._client = MilvusClient(uri=self.uri, token=token) if token else MilvusClient(uri=self.uri)
        self._write_lock = threading.RLock()
        self._sync_lock = threading.Lock()
        self._known: dict[str, str] = {}  # map id -> collection, of collections that exist
        self._map_names = self._read_map_names()

    # -- collections --------------------------------------------------------------------------
    def _read_map_names(self) -> dict[str, str]:
        """collection -> map id, from each collection's description."""
        out = {}
        for name in self._client.list_collections():
            if name.startswith(PREFIX):
                desc = self._client.describe_collection(name).get("description", "")
                if desc and collection_name(desc) == name:
                    out[name] = desc
                    self._known[desc] = name
        return out

    def _name_of(self, map_id: str) -> str | None:
        """The collection of a map, when it exists (looked up once, then remembered)."""
        name = self._known.get(map_id)
        if name is None:
            candidate = collection_name(map_id)
            if self._client.has_collection(candidate):
                self._known[map_id], self._map_names[candidate] = candidate, map_id
                name = candidate
        return name

    def _ensure(self, map_id: str) -> str:
        name = self._known.get(map_id)
        if name is None:
            name = collection_name(map_id)
            if not self._client.has_collection(name):
                from pymilvus import DataType

                schema = self._client.create_schema(auto_id=False, description=map_id)
                schema.add_field("id", DataType.INT64, is_primary=True)
                schema.add_field("vector", DataType.FLOAT_VECTOR, dim=self.dim)
                params = self._client.prepare_index_params()
                params.add_index(field_name="vector", index_type="FLAT", metric_type="IP")
                self._client.create_collection(name, schema=schema, index_params=params, consistency_level="Strong")
            self._known[map_id], self._map_names[name] = name, map_id
        return name

    # -- writes -------------------------------------------------------------------------------
    def add(self, map_id: str, node_ids: np.ndarray, vectors: np.ndarray) -> None:
        """Insert or replace vectors float32 (n, dim) under ids int64 (n,) in ``map_id``."""
        vecs = _normalised(vectors, self.dim, "vectors")
        ids = node_ids_of(node_ids, len(vecs))
        if not len(ids):
            return
        with self._write_lock:
            name = self._ensure(map_id)
            for i in range(0, len(ids), _BATCH):
                rows = [{"id": int(n), "vector": v} for n, v in zip(ids[i:i + _BATCH], vecs[i:i + _BATCH].tolist())]
                self._client.upsert(name, rows)

    def remove(self, map_id: str, node_ids: np.ndarray) -> None:
        ids = node_ids_of(node_ids)
        with self._write_lock:
            name = self._name_of(map_id)
            if name is None or not len(ids):
                return
            self._client.delete(name, ids=[int(i) for i in ids])
            if self._count(name) == 0:
                self._client.drop_collection(name)
                self._known.pop(map_id, None)
                self._map_names.pop(name, None)

    # -- reads --------------------------------------------------------------------------------
    def search(self, queries: np.ndarray, k: int, *, map_ids: Sequence[str],
               allowed_ids: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Top ``k`` by cosine over ``map_ids`` (and ``allowed_ids`` int64 when given); missing
        slots id -1, similarity -inf."""
        q, allowed, out_sims, out_ids, empty = search_arguments(queries, k, map_ids, allowed_ids, self.dim, _normalised)
        if empty:
            return out_sims, out_ids
        flt = "" if allowed is None else f"id in [{','.join(str(int(i)) for i in allowed)}]"
        sims = [[] for _ in range(len(q))]
        for map_id in sorted(set(map_ids)):
            name = self._name_of(map_id)
            if name is None:
                continue
            hits = self._client.search(name, data=q.tolist(), limit=k, filter=flt, anns_field="vector",
                                       search_params={"metric_type": "IP"}, output_fields=[])
            for row, per_query in zip(sims, hits):
                row.extend((float(h["distance"]), int(h["id"])) for h in per_query)
        for r, row in enumerate(sims):
            row.sort(key=lambda h: (-h[0], h[1]))
            for c, (sim, nid) in enumerate(row[:k]):
                out_sims[r, c], out_ids[r, c] = sim, nid
        return out_sims, out_ids

    def _count(self, name: str) -> int:
        res = self._client.query(name, filter="", output_fields=["count(*)"])
        return int(res[0]["count(*)"]) if res else 0

    def count(self, map_id: str) -> int:
        name = self._name_of(map_id)
        return self._count(name) if name is not None else 0

    def __len__(self) -> int:
        return sum(self._count(n) for n in list(self._known.values()))

    def map_ids(self) -> list[str]:
        return sorted(m for m, n in self._known.items() if self._count(n))

    def contents(self, map_id: str) -> tuple[np.ndarray, np.ndarray]:
        """(ids int64 (n,) sorted, vectors float32 (n, dim)) of one map (for checks and tests)."""
        name = self._name_of(map_id)
        ids, vecs, cursor = [], [], -(2 ** 63)
        while name is not None:
            rows = self._client.query(name, filter=f"id > {cursor}", output_fields=["id", "vector"],
                                      limit=_QUERY_PAGE)
            if not rows:
                break
            rows.sort(key=lambda r: r["id"])
            ids.extend(int(r["id"]) for r in rows)
            vecs.extend(np.asarray(r["vector"], np.float32) for r in rows)
            cursor = ids[-1]
            if len(rows) < _QUERY_PAGE:
                break
        if not ids:
            return np.zeros(0, np.int64), np.zeros((0, self.dim), np.float32)
        return np.array(ids, np.int64), np.stack(vecs)

    # -- the store ----------------------------------------------------------------------------
    def sync(self, store: "Store") -> int:
        """Apply the store's changes after ``applied_seq`` (up to its current last seq)."""
        with self._sync_lock:
            target = store.last_seq()
            applied = 0
            for change in store.changes_since(self.applied_seq, self.model_version, upto=target):
                if change.kind == "add":
                    self.add(change.map_id, change.node_ids, change.vectors)
                else:
                    self.remove(change.map_id, change.node_ids)
                applied += 1
            self.applied_seq = max(self.applied_seq, target)
            self.store_id = store.store_id
            if applied:
                self._write_meta()
            return applied

    def sync_own(self, store: "Store", seq: int, map_id: str, node_ids: np.ndarray, vectors: np.ndarray,
                 model_version: str) -> int:
        """A plain :meth:`sync` (the caller's vectors are not taken: this backend is for comparison)."""
        return self.sync(store)

    def rebuild(self, store: "Store") -> None:
        """Drop every map collection and reload the store's embeddings of ``model_version``."""
        with self._sync_lock, self._write_lock:
            start = time.perf_counter()
            target = store.last_seq()
            for name in self._client.list_collections():
                if name.startswith(PREFIX):
                    self._client.drop_collection(name)
            self._known.clear()
            self._map_names.clear()
            total = 0
            for ids, vecs, maps in store.iter_embeddings(self.model_version):
                for map_id in np.unique(maps):
                    mask = maps == map_id
                    self.add(str(map_id), ids[mask], vecs[mask])
                    total += int(mask.sum())
            self.applied_seq, self.store_id = target, store.store_id
            self._write_meta()
            log.info("Milvus index rebuilt from the store: %d vectors in %d maps, model %r, seq %d, %.2f s",
                     total, len(self._known), self.model_version, target, time.perf_counter() - start)
        self.sync(store)

    # -- progress -----------------------------------------------------------------------------
    def _write_meta(self) -> None:
        from pymilvus import DataType

        if not self._client.has_collection(META):
            schema = self._client.create_schema(auto_id=False, description="sgalign index progress")
            schema.add_field("id", DataType.INT64, is_primary=True)
            schema.add_field("vector", DataType.FLOAT_VECTOR, dim=2)
            schema.add_field("info", DataType.VARCHAR, max_length=4096)
            params = self._client.prepare_index_params()
            params.add_index(field_name="vector", index_type="FLAT", metric_type="L2")
            self._client.create_collection(META, schema=schema, index_params=params, consistency_level="Strong")
        info = json.dumps({"applied_seq": self.applied_seq, "store_id": self.store_id,
                           "model_version": self.model_version, "dim": self.dim})
        self._client.upsert(META, [{"id": 0, "vector": [0.0, 0.0], "info": info}])

    def _read_meta(self) -> dict | None:
        if not self._client.has_collection(META):
            return None
        rows = self._client.query(META, filter="id == 0", output_fields=["info"])
        return json.loads(rows[0]["info"]) if rows else None

    def save(self, path: str | Path | None = None) -> None:
        """Record progress (Milvus persists the vectors itself; ``path`` is unused)."""
        with self._sync_lock:
            self._write_meta()

    def close(self) -> None:
        self._client.close()

    @classmethod
    def open(cls, store: "Store", uri: str, dim: int, model_version: str, *, token: str = "") -> "MilvusIndex":
        """The index at ``uri`` caught up with ``store``: replays newer changes when its recorded
        progress matches this store and model, else rebuilds (logged with the reason)."""
        index = cls(uri, dim, model_version=model_version, token=token)
        meta = index._read_meta()
        last = store.last_seq()
        if meta is None:
            reason = f"no index progress recorded in Milvus at {uri}"
        elif meta.get("model_version") != model_version or int(meta.get("dim", -1)) != dim:
            reason = f"Milvus index holds model {meta.get('model_version')!r} dim {meta.get('dim')}"
        elif meta.get("store_id") and meta["store_id"] != store.store_id:
            reason = "Milvus index was made from another database"
        elif int(meta["applied_seq"]) > last:
            reason = f"Milvus index is ahead of the store (seq {meta['applied_seq']} > {last})"
        else:
            reason = None
        if reason is not None:
            log.warning("rebuilding the Milvus index from the store: %s", reason)
            index.rebuild(store)
            return index
        index.applied_seq, index.store_id = int(meta["applied_seq"]), str(meta["store_id"])
        replayed = index.sync(store)
        log.info("Milvus index at %s replayed %d changes to seq %d", uri, replayed, index.applied_seq)
        return index
