"""The repository: every read and write of the store, each write one transaction.

Sequence numbers. Every write appends a row to ``changes`` in its own transaction; the row's
autoincrement ``seq`` is the write's sequence number. An index records the last ``seq`` it
applied and replays ``changes_since`` it. Replay is only safe if no change with a smaller ``seq``
can become visible after a larger one was seen:

* SQLite serialises writers (``BEGIN IMMEDIATE``): ``seq`` order is commit order.
* PostgreSQL hands out sequence values at insert time, so two transactions could commit out of
  ``seq`` order and a replica that already saw 11 would never see 10. Writers therefore take a
  transaction-scoped advisory lock (``pg_advisory_xact_lock``) just before they insert their
  change row, as the last step of the transaction; it is released by the commit. Allocation and
  commit are thus serialised (the critical section is one insert and the commit; the heavy
  inserts of nodes and embeddings run before it, concurrently), so ``seq`` order is commit order
  here too, and ``last_seq()`` is a safe watermark: every change up to it is committed.

Replay is also idempotent (an index upserts adds and ignores deletes of absent ids), so an index
rebuilt while writes continue may safely replay changes it already holds.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Iterator, Sequence

import numpy as np
from sqlalchemy import Engine, delete, func, insert, select
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from sgalign_client.fragment import Fragment
from sgalign_server.store import codec
from sgalign_server.store.db import make_engine, migrate, sqlite_url, take_seq_lock, write_connection
from sgalign_server.store.errors import DuplicateKey, NotFound
from sgalign_server.store.models import (
    ChangeRow, EdgeRow, EmbeddingRow, FragmentRow, MapRow, MetaRow, NodeRow, SessionRow,
)
from sgalign_server.store.values import Change, MapInfo, NodeRef, SessionInfo, StoredFragment

__all__ = ["Change", "MapInfo", "NodeRef", "SessionInfo", "Store", "StoredFragment"]

_CHUNK = 500  # ids per IN (...) clause


def _chunks(ids: Sequence[int]) -> Iterator[list[int]]:
    ids = [int(i) for i in ids]
    for i in range(0, len(ids), _CHUNK):
        yield ids[i:i + _CHUNK]


def _check_vectors(vectors: np.ndarray, num_nodes: int) -> np.ndarray:
    arr = np.asarray(vectors)
    if arr.ndim != 2 or arr.shape[0] != num_nodes:
        raise ValueError(f"embeddings: shape {tuple(arr.shape)}, expected ({num_nodes}, D)")
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    if not np.isfinite(arr).all():
        raise ValueError("embeddings: contains NaN or Inf")
    return arr


class Store:
    """The source of truth. Thread-safe: each call uses its own connection and transaction."""

    def __init__(self, engine: Engine):
        self._engine = engine
        self._store_id: str | None = None

    # -- lifecycle ---------------------------------------------------------------------------
    @classmethod
    def open(cls, url: str, *, create: bool = True) -> "Store":
        """Connect to ``url`` and migrate its schema to head."""
        engine = make_engine(url, create=create)
        migrate(engine)
        return cls(engine)

    sqlite_url = staticmethod(sqlite_url)

    @property
    def engine(self) -> Engine:
        return self._engine

    @property
    def dialect(self) -> str:
        return self._engine.dialect.name

    @property
    def store_id(self) -> str:
        """A UUID made when this database's schema was created."""
        if self._store_id is None:
            with Session(self._engine) as s:
                self._store_id = s.scalar(select(MetaRow.value).where(MetaRow.key == "store_id")) or ""
        return self._store_id

    def close(self) -> None:
        self._engine.dispose()

    @contextmanager
    def _write(self) -> Iterator[Session]:
        """One write transaction (BEGIN IMMEDIATE on SQLite); committed when the block ends."""
        with write_connection(self._engine) as conn, conn.begin(), Session(bind=conn, autoflush=False) as s:
            yield s
            s.flush()

    def _log(self, s: Session, kind: str, map_name: str, fragment_id: int, node_ids: np.ndarray,
             model_version: str | None) -> int:
        """Append the change row; the last statement before commit (see the module docstring)."""
        take_seq_lock(s.connection())
        row = ChangeRow(kind=kind, map_name=map_name, fragment_id=fragment_id, model_version=model_version,
                        node_ids=codec.ids_to_blob(node_ids), created_at=time.time())
        s.add(row)
        s.flush()
        return int(row.seq)

    def _insert_ignore(self, s: Session, model: type, keys: list[str], **values: object) -> None:
        ins = (pg_insert if self.dialect == "postgresql" else sqlite_insert)(model).values(**values)
        s.execute(ins.on_conflict_do_nothing(index_elements=keys))

    # -- writes ------------------------------------------------------------------------------
    def add_fragment(self, fragment: Fragment, embeddings: np.ndarray, model_version: str,
                     content_hash: str) -> StoredFragment:
        """Store a fragment with its embeddings float32 (len(nodes), D) in one transaction.

        Raises DuplicateKey when ``fragment.key`` is non-empty and already stored in its map.
        """
        vectors = _check_vectors(embeddings, len(fragment.nodes))
        try:
            with self._write() as s:
                now = time.time()
                self._insert_ignore(s, MapRow, ["name"], name=fragment.map_id, created_at=now)
                map_pk = s.scalar(select(MapRow.id).where(MapRow.name == fragment.map_id))
                self._insert_ignore(s, SessionRow, ["map_pk", "name"], map_pk=map_pk, name=fragment.session,
                                    created_at=now)
                session_pk = s.scalar(select(SessionRow.id).where(SessionRow.map_pk == map_pk,
                                                                  SessionRow.name == fragment.session))
                if fragment.key:
                    existing = self._find_by_key(s, fragment.map_id, fragment.key)
                    if existing is not None:
                        raise DuplicateKey(existing)
                frag = FragmentRow(
                    map_pk=map_pk, session_pk=session_pk, key=fragment.key, content_hash=content_hash,
                    frame=fragment.frame, timestamp=fragment.timestamp,
                    attributes=codec.fragment_attributes_json(fragment), num_nodes=len(fragment.nodes),
                    num_edges=len(fragment.edges), model_version=model_version, seq=0, created_at=now,
                )
                s.add(frag)
                s.flush()
                node_ids = np.zeros(0, dtype=np.int64)
                if fragment.nodes:  # one bulk INSERT ... RETURNING, ids in node order
                    node_ids = np.array(s.scalars(
                        insert(NodeRow).returning(NodeRow.id, sort_by_parameter_order=True),
                        [codec.node_values(n, frag.id, i) for i, n in enumerate(fragment.nodes)],
                    ).all(), dtype=np.int64)
                if fragment.edges:
                    s.execute(insert(EdgeRow), codec.edge_values(fragment, frag.id))
                s.add(EmbeddingRow(
                    fragment_id=frag.id, model_version=model_version, num_nodes=len(node_ids),
                    dim=int(vectors.shape[1]), node_ids=codec.ids_to_blob(node_ids),
                    vectors=vectors.astype(codec.F32).tobytes(), created_at=now,
                ))
                s.flush()
                frag.seq = self._log(s, "add", fragment.map_id, frag.id, node_ids, model_version)
                stored = StoredFragment(
                    fragment_id=int(frag.id), map_id=fragment.map_id, session=fragment.session,
                    key=fragment.key, content_hash=content_hash, node_ids=tuple(int(i) for i in node_ids),
                    node_keys=tuple(n.id for n in fragment.nodes), seq=int(frag.seq), created_at=now,
                    model_version=model_version, num_edges=len(fragment.edges),
                )
        except IntegrityError:
            # PostgreSQL: a concurrent upload of the same key committed first.
            existing = self.find_by_key(fragment.map_id, fragment.key) if fragment.key else None
            if existing is None:
                raise
            raise DuplicateKey(existing) from None
        return stored

    def _delete_fragment_rows(self, s: Session, frag_id: int, map_name: str) -> int:
        node_ids = np.array(
            s.scalars(select(NodeRow.id).where(NodeRow.fragment_id == frag_id).order_by(NodeRow.position)).all(),
            dtype=np.int64,
        )
        for model in (EmbeddingRow, EdgeRow, NodeRow):
            s.execute(delete(model).where(model.fragment_id == frag_id))
        s.execute(delete(FragmentRow).where(FragmentRow.id == frag_id))
        return self._log(s, "delete", map_name, frag_id, node_ids, None)

    def delete_fragment(self, fragment_id: int) -> int:
        """Delete a fragment and everything of it; returns the delete's sequence number."""
        with self._write() as s:
            map_name = s.scalar(select(MapRow.name).join(FragmentRow, FragmentRow.map_pk == MapRow.id)
                                .where(FragmentRow.id == int(fragment_id)))
            if map_name is None:
                raise NotFound(f"fragment_id: no fragment {fragment_id}")
            return self._delete_fragment_rows(s, int(fragment_id), map_name)

    def delete_session(self, map_id: str, session: str) -> list[int]:
        """Delete every fragment of a session (one transaction); returns their ids."""
        with self._write() as s:
            ids = list(s.scalars(
                select(FragmentRow.id).join(MapRow, FragmentRow.map_pk == MapRow.id)
                .join(SessionRow, FragmentRow.session_pk == SessionRow.id)
                .where(MapRow.name == map_id, SessionRow.name == session).order_by(FragmentRow.id)
            ).all())
            if not ids:
                raise NotFound(f"session: no fragments of session {session!r} in map {map_id!r}")
            for fid in ids:
                self._delete_fragment_rows(s, fid, map_id)
            return [int(i) for i in ids]

    def replace_embeddings(self, fragment_id: int, vectors: np.ndarray, model_version: str) -> int:
        """Store (or overwrite) a fragment's embeddings for ``model_version``; returns the new seq."""
        with self._write() as s:
            row = s.execute(select(FragmentRow, MapRow.name).join(MapRow, FragmentRow.map_pk == MapRow.id)
                            .where(FragmentRow.id == int(fragment_id))).first()
            if row is None:
                raise NotFound(f"fragment_id: no fragment {fragment_id}")
            frag, map_name = row
            vecs = _check_vectors(vectors, frag.num_nodes)
            node_ids = np.array(s.scalars(select(NodeRow.id).where(NodeRow.fragment_id == frag.id)
                                          .order_by(NodeRow.position)).all(), dtype=np.int64)
            s.execute(delete(EmbeddingRow).where(EmbeddingRow.fragment_id == frag.id,
                                                 EmbeddingRow.model_version == model_version))
            s.add(EmbeddingRow(
                fragment_id=frag.id, model_version=model_version, num_nodes=frag.num_nodes,
                dim=int(vecs.shape[1]), node_ids=codec.ids_to_blob(node_ids),
                vectors=vecs.astype(codec.F32).tobytes(), created_at=time.time(),
            ))
            frag.model_version = model_version
            s.flush()
            return self._log(s, "add", map_name, frag.id, node_ids, model_version)

    # -- reads -------------------------------------------------------------------------------
    def _fragment_query(self):  # noqa: ANN202
        return (select(FragmentRow, MapRow.name, SessionRow.name)
                .join(MapRow, FragmentRow.map_pk == MapRow.id)
                .join(SessionRow, FragmentRow.session_pk == SessionRow.id))

    def _stored(self, s: Session, rows: Sequence[tuple[FragmentRow, str, str]]) -> list[StoredFragment]:
        nodes: dict[int, list[tuple[int, str]]] = {int(r[0].id): [] for r in rows}
        for chunk in _chunks(list(nodes)):
            for nid, fid, key in s.execute(select(NodeRow.id, NodeRow.fragment_id, NodeRow.key)
                                           .where(NodeRow.fragment_id.in_(chunk))
                                           .order_by(NodeRow.fragment_id, NodeRow.position)):
                nodes[int(fid)].append((int(nid), key))
        return [
            StoredFragment(
                fragment_id=int(f.id), map_id=m, session=sess, key=f.key, content_hash=f.content_hash,
                node_ids=tuple(n for n, _ in nodes[int(f.id)]), node_keys=tuple(k for _, k in nodes[int(f.id)]),
                seq=int(f.seq), created_at=float(f.created_at), model_version=f.model_version,
                num_edges=int(f.num_edges),
            )
            for f, m, sess in rows
        ]

    def _find_by_key(self, s: Session, map_id: str, key: str) -> StoredFragment | None:
        rows = s.execute(self._fragment_query().where(MapRow.name == map_id, FragmentRow.key == key)).all()
        return self._stored(s, rows)[0] if rows else None

    def find_by_key(self, map_id: str, key: str) -> StoredFragment | None:
        if not key:
            return None
        with Session(self._engine) as s:
            return self._find_by_key(s, map_id, key)

    def get_fragment(self, fragment_id: int) -> tuple[StoredFragment, Fragment]:
        """The stored fragment and its domain value, equal to the one added (arrays bit-identical)."""
        with Session(self._engine) as s:
            rows = s.execute(self._fragment_query().where(FragmentRow.id == int(fragment_id))).all()
            if not rows:
                raise NotFound(f"fragment_id: no fragment {fragment_id}")
            frag, map_name, session_name = rows[0]
            nodes = list(s.scalars(select(NodeRow).where(NodeRow.fragment_id == frag.id).order_by(NodeRow.position)))
            edges = list(s.scalars(select(EdgeRow).where(EdgeRow.fragment_id == frag.id).order_by(EdgeRow.position)))
            stored = self._stored(s, rows)[0]
            return stored, codec.fragment_from_rows(frag, map_name, session_name, nodes, edges)

    def list_fragments(self, map_id: str | None = None, session: str | None = None) -> list[StoredFragment]:
        """Fragments in id order, optionally of one map and/or one session."""
        q = self._fragment_query()
        if map_id is not None:
            q = q.where(MapRow.name == map_id)
        if session is not None:
            q = q.where(SessionRow.name == session)
        with Session(self._engine) as s:
            return self._stored(s, s.execute(q.order_by(FragmentRow.id)).all())

    def list_maps(self) -> list[MapInfo]:
        """Maps that hold at least one fragment, by name."""
        q = (select(MapRow.name, func.count(func.distinct(FragmentRow.session_pk)), func.count(FragmentRow.id),
                    func.sum(FragmentRow.num_nodes))
             .join(FragmentRow, FragmentRow.map_pk == MapRow.id).group_by(MapRow.name).order_by(MapRow.name))
        with Session(self._engine) as s:
            return [MapInfo(m, int(ns), int(nf), int(nn or 0)) for m, ns, nf, nn in s.execute(q)]

    def list_sessions(self, map_id: str) -> list[SessionInfo]:
        """Sessions of a map that hold at least one fragment, by name ([] for an unknown map)."""
        q = (select(SessionRow.name, func.count(FragmentRow.id), func.sum(FragmentRow.num_nodes),
                    func.min(FragmentRow.created_at), func.max(FragmentRow.created_at))
             .join(FragmentRow, FragmentRow.session_pk == SessionRow.id)
             .join(MapRow, SessionRow.map_pk == MapRow.id)
             .where(MapRow.name == map_id).group_by(SessionRow.name).order_by(SessionRow.name))
        with Session(self._engine) as s:
            return [SessionInfo(map_id, name, int(nf), int(nn or 0), float(lo), float(hi))
                    for name, nf, nn, lo, hi in s.execute(q)]

    def node_refs(self, node_ids: Sequence[int]) -> dict[int, NodeRef]:
        """Where each stored node lives; ids not in the store are absent from the result."""
        out: dict[int, NodeRef] = {}
        q = (select(NodeRow.id, NodeRow.key, NodeRow.fragment_id, MapRow.name, SessionRow.name)
             .join(FragmentRow, NodeRow.fragment_id == FragmentRow.id)
             .join(MapRow, FragmentRow.map_pk == MapRow.id)
             .join(SessionRow, FragmentRow.session_pk == SessionRow.id))
        with Session(self._engine) as s:
            for chunk in _chunks(sorted({int(i) for i in node_ids})):
                for nid, key, fid, m, sess in s.execute(q.where(NodeRow.id.in_(chunk))):
                    out[int(nid)] = NodeRef(int(nid), key, int(fid), m, sess)
        return out

    def fragment_embeddings(self, fragment_id: int, model_version: str) -> tuple[np.ndarray, np.ndarray]:
        """(node ids int64 (n,), vectors float32 (n, D)) in node order."""
        with Session(self._engine) as s:
            row = s.get(EmbeddingRow, (int(fragment_id), model_version))
            if row is None:
                raise NotFound(f"fragment_id: no embeddings of fragment {fragment_id} for model {model_version!r}")
            return codec.ids_from_blob(row.node_ids), codec.vectors_from_blob(row.vectors, row.num_nodes, row.dim)

    def last_seq(self) -> int:
        """The newest sequence number (0 for an empty store); every change up to it is committed."""
        with Session(self._engine) as s:
            return int(s.scalar(select(func.coalesce(func.max(ChangeRow.seq), 0))))

    def model_versions(self) -> dict[str, int]:
        """Model version -> number of node embeddings stored for it."""
        with Session(self._engine) as s:
            q = select(EmbeddingRow.model_version, func.sum(EmbeddingRow.num_nodes)).group_by(EmbeddingRow.model_version)
            return {v: int(n) for v, n in s.execute(q)}

    def changes_since(self, seq: int, model_version: str, *, limit: int | None = None,
                      upto: int | None = None, page: int = 500) -> Iterator[Change]:
        """Changes with ``seq < change.seq <= upto`` in seq order, at most ``limit`` of them.

        Adds of other model versions are skipped, and so are adds whose fragment was deleted
        since (its delete tombstone follows later in the log). An add carries the fragment's
        current vectors for ``model_version``.
        """
        cursor, yielded = int(seq), 0
        while limit is None or yielded < limit:
            q = select(ChangeRow).where(ChangeRow.seq > cursor)
            if upto is not None:
                q = q.where(ChangeRow.seq <= upto)
            with Session(self._engine) as s:
                rows = list(s.scalars(q.order_by(ChangeRow.seq).limit(page)))
                wanted = sorted({r.fragment_id for r in rows if r.kind == "add" and r.model_version == model_version})
                embs: dict[int, EmbeddingRow] = {}
                for chunk in _chunks(wanted):
                    embs.update((e.fragment_id, e) for e in s.scalars(select(EmbeddingRow).where(
                        EmbeddingRow.fragment_id.in_(chunk), EmbeddingRow.model_version == model_version)))
            for r in rows:
                cursor = r.seq
                if r.kind == "delete":
                    change = Change(int(r.seq), "delete", r.map_name, codec.ids_from_blob(r.node_ids), None)
                elif r.model_version == model_version and r.fragment_id in embs:
                    e = embs[r.fragment_id]
                    change = Change(int(r.seq), "add", r.map_name, codec.ids_from_blob(e.node_ids),
                                    codec.vectors_from_blob(e.vectors, e.num_nodes, e.dim))
                else:
                    continue
                yield change
                yielded += 1
                if limit is not None and yielded >= limit:
                    return
            if len(rows) < page:
                return

    def iter_embeddings(self, model_version: str, *, map_id: str | None = None,
                        batch: int = 10_000) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Every stored embedding of ``model_version`` in batches of about ``batch`` nodes:
        (node ids int64 (n,), vectors float32 (n, D), map ids object (n,) of str)."""
        cursor = -1
        q = (select(EmbeddingRow.fragment_id, EmbeddingRow.num_nodes, EmbeddingRow.dim, EmbeddingRow.node_ids,
                    EmbeddingRow.vectors, MapRow.name)
             .join(FragmentRow, EmbeddingRow.fragment_id == FragmentRow.id)
             .join(MapRow, FragmentRow.map_pk == MapRow.id)
             .where(EmbeddingRow.model_version == model_version))
        if map_id is not None:
            q = q.where(MapRow.name == map_id)
        ids: list[np.ndarray] = []
        vecs: list[np.ndarray] = []
        maps: list[np.ndarray] = []
        pending = 0
        while True:
            with Session(self._engine) as s:
                rows = s.execute(q.where(EmbeddingRow.fragment_id > cursor)
                                 .order_by(EmbeddingRow.fragment_id).limit(256)).all()
            for fid, n, dim, id_blob, vec_blob, name in rows:
                cursor = fid
                if n == 0:
                    continue
                ids.append(codec.ids_from_blob(id_blob))
                vecs.append(codec.vectors_from_blob(vec_blob, n, dim))
                maps.append(np.full(n, name, dtype=object))
                pending += n
                if pending >= batch:
                    yield np.concatenate(ids), np.concatenate(vecs), np.concatenate(maps)
                    ids, vecs, maps, pending = [], [], [], 0
            if len(rows) < 256:
                break
        if pending:
            yield np.concatenate(ids), np.concatenate(vecs), np.concatenate(maps)
