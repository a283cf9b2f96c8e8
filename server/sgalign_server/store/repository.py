"""The repository: every read and write of the store, each write one transaction.

Group commit: concurrent ``add_fragment`` calls share one transaction (one fsync), each caller
released only after that transaction committed (group_commit.py); ``add_fragments`` stores a
whole batch in one transaction. Either way each fragment still gets its own change row.

Sequence numbers. Every write appends a row to ``changes`` in its transaction (one per fragment
added or deleted); the row's autoincrement ``seq`` is the write's sequence number. An index records the last ``seq`` it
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

import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, Iterator, Sequence

import numpy as np
from sqlalchemy import Engine, bindparam, delete, func, insert, select, text, update
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from sgalign_client.fragment import Fragment
from sgalign_server.store import codec
from sgalign_server.store.db import make_engine, migrate, sqlite_url, take_seq_lock, write_connection
from sgalign_server.store.errors import DuplicateKey, NotFound
from sgalign_server.store.group_commit import GroupCommit
from sgalign_server.store.models import (
    ChangeRow, EdgeRow, EmbeddingRow, FragmentRow, MapRow, MergeRecordRow, MetaRow, NodeRow, SessionRow,
)
from sgalign_server.store.values import Change, MapInfo, NodeRef, SessionInfo, StoredFragment, check_names

__all__ = ["Change", "MapInfo", "NodeRef", "SessionInfo", "Store", "StoredFragment"]

_CHUNK = 500  # ids per IN (...) clause


def _chunks(ids: Sequence[int]) -> Iterator[list[int]]:
    ids = [int(i) for i in ids]
    for i in range(0, len(ids), _CHUNK):
        yield ids[i:i + _CHUNK]


def _chunks_of(values: Sequence[str]) -> Iterator[list[str]]:
    for i in range(0, len(values), _CHUNK):
        yield list(values[i:i + _CHUNK])


_FRAGMENTS, _NODES, _EDGES, _EMBEDDINGS, _CHANGES = (
    m.__table__ for m in (FragmentRow, NodeRow, EdgeRow, EmbeddingRow, ChangeRow))


def _pg_unnest_insert(conn, table, rows: list[dict], returning: Sequence[str] = ()) -> list[tuple]:  # noqa: ANN001
    """PostgreSQL: ``rows`` (dicts with the same keys) in ONE ``INSERT ... SELECT FROM unnest(arrays)``
    with binary parameters; RETURNING ``returning`` columns (in no particular order).

    10x faster than SQLAlchemy's multi-VALUES executemany for 1,000 node rows here (40 vs 400 ms):
    psycopg parses one short statement instead of one with 15,000 placeholders, and bytea goes
    binary instead of hex-escaped."""
    cols = list(rows[0])
    types = {c: table.c[c].type.compile(dialect=conn.dialect) for c in cols}
    sql = (f"INSERT INTO {table.name} ({', '.join(cols)}) SELECT * FROM unnest("
           + ", ".join(f"%({c})b::{types[c]}[]" for c in cols) + ")"
           + (f" RETURNING {', '.join(returning)}" if returning else ""))
    result = conn.exec_driver_sql(sql, {c: [r[c] for r in rows] for c in cols})
    return [tuple(r) for r in result] if returning else []


@dataclass(frozen=True)
class _Insert:
    """One fragment to store: its embeddings already checked (float32 (len(nodes), D))."""

    fragment: Fragment
    vectors: np.ndarray
    model_version: str
    content_hash: str
    before_commit: Callable[[StoredFragment], None] | None = None


def _check_vectors(vectors: np.ndarray, num_nodes: int) -> np.ndarray:
    arr = np.asarray(vectors)
    if arr.ndim != 2 or arr.shape[0] != num_nodes:
        raise ValueError(f"embeddings: shape {tuple(arr.shape)}, expected ({num_nodes}, D)")
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    if not np.isfinite(arr).all():
        raise ValueError("embeddings: contains NaN or Inf")
    return arr


class Store:
    """The source of truth. Thread-safe: each call uses its own connection and transaction.

    ``group_commit`` (default on): concurrent :meth:`add_fragment` calls share transactions of up
    to ``max_batch`` fragments (group_commit.py); off, each call is its own transaction.
    """

    def __init__(self, engine: Engine, *, group_commit: bool = True, max_batch: int = 64):
        self._engine = engine
        self._store_id: str | None = None
        # SQLite has one writer at a time and its busy handler polls with growing sleeps, so the
        # writers of this process queue here instead (woken at once on release).
        self._local_writer = threading.Lock() if engine.dialect.name == "sqlite" else None
        self._group: GroupCommit | None = GroupCommit(self._commit_group, max_batch=max_batch) if group_commit else None

    # -- lifecycle ---------------------------------------------------------------------------
    @classmethod
    def open(cls, url: str, *, create: bool = True, group_commit: bool = True, max_batch: int = 64) -> "Store":
        """Connect to ``url`` and migrate its schema to head."""
        engine = make_engine(url, create=create)
        migrate(engine)
        return cls(engine, group_commit=group_commit, max_batch=max_batch)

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
    def _write(self, *, relaxed: bool = False) -> Iterator[Session]:
        """One write transaction (BEGIN IMMEDIATE on SQLite); committed when the block ends.

        ``relaxed``: a commit that need not survive a power cut (a cache such as the merge
        records): on SQLite the connection runs it with ``synchronous=NORMAL`` (no fsync of its
        own; WAL mode keeps the file consistent, and the next FULL commit syncs it too), on
        PostgreSQL with ``synchronous_commit`` off. Either way it is atomic and never corrupts."""
        local = self._local_writer
        if local is not None:
            local.acquire()
        try:
            with write_connection(self._engine) as conn:
                sqlite_relaxed = relaxed and conn.dialect.name == "sqlite"
                if sqlite_relaxed:  # outside any transaction: SQLite refuses to change it inside one
                    conn.connection.dbapi_connection.execute("PRAGMA synchronous=NORMAL")
                try:
                    with conn.begin(), Session(bind=conn, autoflush=False) as s:
                        if relaxed and conn.dialect.name == "postgresql":
                            s.execute(text("SET LOCAL synchronous_commit TO OFF"))
                        yield s
                        s.flush()
                finally:
                    if sqlite_relaxed:
                        try:
                            conn.connection.dbapi_connection.execute("PRAGMA synchronous=FULL")
                        except Exception:  # never hand a relaxed connection back to the pool
                            conn.invalidate()
                            raise
        finally:
            if local is not None:
                local.release()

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
                     content_hash: str, *, before_commit: Callable[[StoredFragment], None] | None = None,
                     ) -> StoredFragment:
        """Store a fragment with its embeddings float32 (len(nodes), D), committed before it returns.

        Concurrent calls are group-committed (see group_commit.py): several fragments may share
        one transaction, each caller released only after the commit that holds its rows.
        Raises DuplicateKey when ``fragment.key`` is non-empty and already stored in its map
        (also when an earlier fragment of the same transaction took the key).

        ``before_commit(stored)`` runs inside the transaction, once the fragment's ids are known and
        before the commit, so the caller can note its own write before a reader of the change log
        (another thread of this process) can see it committed. It runs again if the transaction is
        retried, and a fragment it was called for exists only if this call returns it.
        """
        check_names(fragment)
        item = _Insert(fragment, _check_vectors(embeddings, len(fragment.nodes)), model_version, content_hash,
                       before_commit)
        if self._group is None:
            outcome = self._insert_batch([item], strict=False)[0]
            if isinstance(outcome, DuplicateKey):
                raise outcome
            return outcome
        return self._group.submit(item)

    def add_fragments(self, items: Sequence[tuple[Fragment, np.ndarray, str]], model_version: str) -> list[StoredFragment]:
        """Store many fragments in ONE transaction (one fsync); their StoredFragments in order.

        ``items``: (fragment, embeddings float32 (len(nodes), D), content hash) per fragment.
        Idempotent by key: a fragment whose non-empty key is already stored in its map (or
        taken by an earlier item of the same call) with the same content hash is not written
        again, its entry is the original; with another content hash it raises DuplicateKey and
        nothing of the call is stored. Bad embeddings (ValueError) and names longer than
        ``MAX_NAME_BYTES`` (LimitExceeded) are refused before anything is written.
        """
        for f, _, _ in items:
            check_names(f)
        prepared = [_Insert(f, _check_vectors(v, len(f.nodes)), model_version, h) for f, v, h in items]
        if not prepared:
            return []
        return self._insert_batch(prepared, strict=True)  # type: ignore[return-value]

    def _commit_group(self, items: list["_Insert"]) -> list[StoredFragment | DuplicateKey]:
        return self._insert_batch(items, strict=False)

    def _insert_batch(self, items: list["_Insert"], *, strict: bool) -> list[StoredFragment | DuplicateKey]:
        """Insert ``items`` in one transaction. A key already stored (or taken earlier in the batch):
        ``strict`` -> the original when the content hash is equal, else DuplicateKey is raised and
        the transaction rolled back; not ``strict`` -> a DuplicateKey entry, the others still stored.

        PostgreSQL: a concurrent transaction (another process) may commit the same key between
        our check and our insert; the unique index refuses ours, the transaction is rolled back
        and retried, and the retry's check sees the committed key.
        """
        for attempt in range(len(items) + 2):
            try:
                with self._write() as s:
                    return self._insert_rows(s.connection(), s, items, strict)
            except IntegrityError:
                if attempt >= len(items) + 1 or not any(it.fragment.key for it in items):
                    raise
        raise AssertionError("unreachable")

    def _insert_rows(self, conn, s: Session, items: list["_Insert"], strict: bool) -> list[StoredFragment | DuplicateKey]:  # noqa: ANN001
        out: list[StoredFragment | DuplicateKey | None] = [None] * len(items)
        # 1. Keys: already stored, or repeated within the batch.
        wanted: dict[str, set[str]] = {}
        for it in items:
            if it.fragment.key:
                wanted.setdefault(it.fragment.map_id, set()).add(it.fragment.key)
        existing: dict[tuple[str, str], StoredFragment] = {}
        for map_id, keys in sorted(wanted.items()):
            for chunk in _chunks_of(sorted(keys)):
                rows = s.execute(self._fragment_query().where(MapRow.name == map_id, FragmentRow.key.in_(chunk))).all()
                existing.update(((f.map_id, f.key), f) for f in self._stored(s, rows))
        claimed: dict[tuple[str, str], int] = {}  # key -> index of the batch item that stores it
        new: list[int] = []
        for i, it in enumerate(items):
            k = (it.fragment.map_id, it.fragment.key)
            if not it.fragment.key:
                new.append(i)
            elif k in existing:
                out[i] = self._duplicate(existing[k], it, strict)
            elif k in claimed:
                out[i] = -claimed[k] - 1  # type: ignore[assignment]  # resolved below, once stored
            else:
                claimed[k] = i
                new.append(i)
        now = time.time()
        if new:
            # 2. Maps and sessions of what is written (a refused item creates neither).
            map_pk: dict[str, int] = {}
            for name in sorted({items[i].fragment.map_id for i in new}):
                self._insert_ignore(s, MapRow, ["name"], name=name, created_at=now)
                map_pk[name] = int(s.scalar(select(MapRow.id).where(MapRow.name == name)))
            session_pk: dict[tuple[str, str], int] = {}
            for m, sess in sorted({(items[i].fragment.map_id, items[i].fragment.session) for i in new}):
                self._insert_ignore(s, SessionRow, ["map_pk", "name"], map_pk=map_pk[m], name=sess, created_at=now)
                session_pk[(m, sess)] = int(s.scalar(select(SessionRow.id).where(
                    SessionRow.map_pk == map_pk[m], SessionRow.name == sess)))
            # 3. Bulk inserts (Core executemany, ids back in parameter order).
            frag_ids = [int(i) for i in conn.execute(
                insert(_FRAGMENTS).returning(_FRAGMENTS.c.id, sort_by_parameter_order=True),
                [dict(map_pk=map_pk[items[i].fragment.map_id],
                      session_pk=session_pk[(items[i].fragment.map_id, items[i].fragment.session)],
                      key=items[i].fragment.key, content_hash=items[i].content_hash, frame=items[i].fragment.frame,
                      timestamp=items[i].fragment.timestamp,
                      attributes=codec.fragment_attributes_json(items[i].fragment),
                      num_nodes=len(items[i].fragment.nodes), num_edges=len(items[i].fragment.edges),
                      model_version=items[i].model_version, seq=0, created_at=now) for i in new],
            ).scalars()]
            node_rows = [codec.node_values(n, fid, p) for i, fid in zip(new, frag_ids)
                         for p, n in enumerate(items[i].fragment.nodes)]
            all_node_ids = np.zeros(0, dtype=np.int64)
            if node_rows and self.dialect == "postgresql":
                got = {(int(f), int(p)): int(n) for n, f, p in _pg_unnest_insert(
                    conn, _NODES, node_rows, returning=("id", "fragment_id", "position"))}
                all_node_ids = np.array([got[(r["fragment_id"], r["position"])] for r in node_rows], dtype=np.int64)
            elif node_rows:  # SQLite: a plain executemany (RETURNING in order went row by row), ids read back
                cols = list(node_rows[0])  # straight to the driver: SQLAlchemy's per-row parameter processing cost 15%
                conn.exec_driver_sql(f"INSERT INTO {_NODES.name} ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})",
                                     [tuple(r[c] for c in cols) for r in node_rows])
                got = {}
                for chunk in _chunks(frag_ids):
                    got.update(((int(f), int(p)), int(n)) for n, f, p in conn.execute(
                        select(_NODES.c.id, _NODES.c.fragment_id, _NODES.c.position)
                        .where(_NODES.c.fragment_id.in_(chunk))))
                all_node_ids = np.array([got[(r["fragment_id"], r["position"])] for r in node_rows], dtype=np.int64)
            edge_rows = [e for i, fid in zip(new, frag_ids) for e in codec.edge_values(items[i].fragment, fid)]
            if edge_rows:
                self._insert_many(conn, _EDGES, edge_rows)
            node_ids: list[np.ndarray] = []
            at = 0
            for i in new:
                n = len(items[i].fragment.nodes)
                node_ids.append(all_node_ids[at:at + n])
                at += n
            conn.execute(insert(_EMBEDDINGS), [
                dict(fragment_id=fid, model_version=items[i].model_version, num_nodes=len(ids),
                     dim=int(items[i].vectors.shape[1]), node_ids=codec.ids_to_blob(ids),
                     vectors=items[i].vectors.astype(codec.F32, copy=False).tobytes(), created_at=now)
                for i, fid, ids in zip(new, frag_ids, node_ids)])
            # 4. The change rows last (see the module docstring), one seq per fragment.
            take_seq_lock(conn)
            seqs = [int(q) for q in conn.execute(
                insert(_CHANGES).returning(_CHANGES.c.seq, sort_by_parameter_order=True),
                [dict(kind="add", map_name=items[i].fragment.map_id, fragment_id=fid,
                      model_version=items[i].model_version, node_ids=codec.ids_to_blob(ids), created_at=now)
                 for i, fid, ids in zip(new, frag_ids, node_ids)],
            ).scalars()]
            conn.execute(update(_FRAGMENTS).where(_FRAGMENTS.c.id == bindparam("fid")).values(seq=bindparam("s")),
                         [dict(fid=fid, s=q) for fid, q in zip(frag_ids, seqs)])
            for i, fid, ids, q in zip(new, frag_ids, node_ids, seqs):
                f = items[i].fragment
                out[i] = StoredFragment(
                    fragment_id=fid, map_id=f.map_id, session=f.session, key=f.key,
                    content_hash=items[i].content_hash, node_ids=tuple(int(x) for x in ids),
                    node_keys=tuple(n.id for n in f.nodes), seq=q, created_at=now,
                    model_version=items[i].model_version, num_edges=len(f.edges),
                )
                if items[i].before_commit is not None:
                    items[i].before_commit(out[i])
        for i, o in enumerate(out):  # a key repeated within the batch: against the item that stored it
            if isinstance(o, int):
                out[i] = self._duplicate(out[-o - 1], items[i], strict)  # type: ignore[arg-type]
        return out  # type: ignore[return-value]

    def _insert_many(self, conn, table, rows: list[dict]) -> None:  # noqa: ANN001
        if self.dialect == "postgresql":
            _pg_unnest_insert(conn, table, rows)
        else:
            conn.execute(insert(table), rows)

    @staticmethod
    def _duplicate(original: StoredFragment, item: "_Insert", strict: bool) -> StoredFragment | DuplicateKey:
        if not strict:
            return DuplicateKey(original)
        if original.content_hash == item.content_hash:
            return original
        raise DuplicateKey(original)

    def _delete_fragment_rows(self, s: Session, frag_id: int, map_name: str) -> int:
        node_ids = np.array(
            s.scalars(select(NodeRow.id).where(NodeRow.fragment_id == frag_id).order_by(NodeRow.position)).all(),
            dtype=np.int64,
        )
        for model in (MergeRecordRow, EmbeddingRow, EdgeRow, NodeRow):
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
        return [self._stored_one(f, m, sess, nodes[int(f.id)]) for f, m, sess in rows]

    @staticmethod
    def _stored_one(f: FragmentRow, map_name: str, session_name: str, nodes: Sequence[tuple[int, str]]) -> StoredFragment:
        """The record of fragment row ``f`` whose nodes are ``(node id, key)`` in position order."""
        return StoredFragment(
            fragment_id=int(f.id), map_id=map_name, session=session_name, key=f.key, content_hash=f.content_hash,
            node_ids=tuple(int(n) for n, _ in nodes), node_keys=tuple(k for _, k in nodes),
            seq=int(f.seq), created_at=float(f.created_at), model_version=f.model_version,
            num_edges=int(f.num_edges),
        )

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
            # plain rows (the columns by name, as codec reads them), not ORM objects: no identity-map
            # bookkeeping per row (benchmarks/bench_decode.py)
            nodes = s.execute(select(*NodeRow.__table__.columns).where(NodeRow.fragment_id == frag.id)
                              .order_by(NodeRow.position)).all()
            edges = s.execute(select(*EdgeRow.__table__.columns).where(EdgeRow.fragment_id == frag.id)
                              .order_by(EdgeRow.position)).all()
            stored = self._stored_one(frag, map_name, session_name, [(n.id, n.key) for n in nodes])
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

    def fragment_with_embeddings(self, fragment_id: int, model_version: str
                                 ) -> tuple[StoredFragment, Fragment, np.ndarray]:
        """:meth:`get_fragment` and the fragment's ``model_version`` embeddings float32 (N, D), row i
        for node i; RuntimeError naming ``sgalign-server reindex`` when some node has none."""
        stored, fragment = self.get_fragment(fragment_id)
        ids, vecs = self.fragment_embeddings(fragment_id, model_version)
        order = {int(i): r for r, i in enumerate(ids)}
        missing = [int(i) for i in stored.node_ids if int(i) not in order]
        if missing:
            raise RuntimeError(f"fragment {fragment_id} has no {model_version} embeddings for {len(missing)} "
                               "nodes; run `sgalign-server reindex`")
        return stored, fragment, np.asarray(vecs, dtype=np.float32)[[order[int(i)] for i in stored.node_ids]]

    def last_seq(self) -> int:
        """The newest sequence number (0 for an empty store); every change up to it is committed."""
        with Session(self._engine) as s:
            return int(s.scalar(select(func.coalesce(func.max(ChangeRow.seq), 0))))

    # -- merge records (sgalign_server/merge_records.py) -------------------------------------
    def merge_records(self, map_id: str, fingerprint: str) -> list[tuple[int, int, bytes]]:
        """(fragment id, merge order, payload) of ``map_id``'s merge records written under
        ``fingerprint`` (others are stale), in merge order."""
        q = (select(MergeRecordRow.fragment_id, MergeRecordRow.merge_order, MergeRecordRow.payload)
             .join(FragmentRow, MergeRecordRow.fragment_id == FragmentRow.id)
             .join(MapRow, FragmentRow.map_pk == MapRow.id)
             .where(MapRow.name == map_id, MergeRecordRow.fingerprint == fingerprint)
             .order_by(MergeRecordRow.merge_order, MergeRecordRow.fragment_id))
        with Session(self._engine) as s:
            return [(int(f), int(o), bytes(p)) for f, o, p in s.execute(q)]

    def put_merge_record(self, fragment_id: int, order: int, fingerprint: str, payload: bytes) -> bool:
        """Write (or replace) a fragment's merge record; False, and nothing written, when the
        fragment is no longer stored (deleted while it merged). See :meth:`put_merge_records`."""
        return bool(self.put_merge_records([(fragment_id, order, payload)], fingerprint, replace=True)[0])

    def put_merge_records(self, records: Sequence[tuple[int, int, bytes]], fingerprint: str, *,
                          replace: bool = False) -> list[bool]:
        """Write merge records ``(fragment id, merge order, payload)`` in one transaction with
        relaxed durability (``_write``: a record is a cache of decisions). A record of a fragment
        no longer stored is skipped; without ``replace`` so is one whose fragment already has a
        record under ``fingerprint`` (the first merge recorded wins, e.g. between two replicas),
        while a record under another fingerprint (stale) is replaced. Returns, per record, whether
        it was written."""
        ids = [int(f) for f, _, _ in records]
        for attempt in range(2):
            try:
                with self._write(relaxed=True) as s:
                    present = {int(i) for chunk in _chunks(sorted(set(ids)))
                               for i in s.scalars(select(FragmentRow.id).where(FragmentRow.id.in_(chunk)))}
                    kept: set[int] = set()
                    if not replace:
                        kept = {int(i) for chunk in _chunks(sorted(present)) for i in s.scalars(
                            select(MergeRecordRow.fragment_id).where(MergeRecordRow.fragment_id.in_(chunk),
                                                                     MergeRecordRow.fingerprint == fingerprint))}
                    written, done = [], set()
                    for fid, order, payload in records:
                        ok = int(fid) in present and int(fid) not in kept and int(fid) not in done
                        written.append(ok)
                        if ok:
                            done.add(int(fid))
                            s.execute(delete(MergeRecordRow).where(MergeRecordRow.fragment_id == int(fid)))
                            s.add(MergeRecordRow(fragment_id=int(fid), merge_order=int(order), fingerprint=fingerprint,
                                                 payload=bytes(payload), created_at=time.time()))
                return written
            except IntegrityError:  # PostgreSQL: a fragment deleted between the check and the insert
                if attempt:
                    raise
        raise AssertionError("unreachable")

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
