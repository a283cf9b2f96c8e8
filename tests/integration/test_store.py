"""The persistent store against a real SQLite file and the real PostgreSQL server."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from sqlalchemy import text

from sgalign_client.fragment import Box, Edge, Fragment, Mesh, Node
from sgalign_server.store import DuplicateKey, NotFound, Store, StoreError

D = 16


def full_fragment(rng: np.random.Generator, *, map_id="lab", session="robot1", key="", n=4) -> Fragment:
    """A fragment whose nodes together carry every modality, with awkward values."""
    nodes = []
    for i in range(n):
        pts = rng.normal(size=(int(rng.integers(5, 40)), 3)).astype(np.float32)
        nodes.append(Node(
            id=f"obj_{i}",
            points=pts if i % 4 != 3 else None,
            colors=rng.integers(0, 256, size=pts.shape, dtype=np.uint8) if i % 4 == 0 else None,
            mesh=Mesh(vertices=rng.normal(size=(6, 3)).astype(np.float32),
                      faces=np.array([[0, 1, 2], [3, 4, 5], [0, 2, 4]], dtype=np.int32)) if i % 2 == 0 else None,
            caption=f"a wooden chair number {i} — ünïcode" if i % 3 != 2 else None,
            referrals=(f"left of the table {i}", "near the window") if i % 2 == 1 else (),
            box=Box(center=rng.normal(size=3), size=np.abs(rng.normal(size=3)), yaw=float(rng.uniform(-3, 3))),
            label="chair" if i % 2 else None,
            attributes={"source": "test", "i": str(i)} if i % 2 == 0 else {},
        ))
    edges = tuple(Edge(f"obj_{i}", f"obj_{(i + 1) % n}", "next to") for i in range(n))
    return Fragment(nodes=tuple(nodes), edges=edges, map_id=map_id, session=session, key=key, frame="odom",
                    timestamp=1_700_000_000.123456789, attributes={"robot": session})


def vectors(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, D)).astype(np.float32)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_round_trip_every_modality(store):
    rng = np.random.default_rng(1)
    frag = full_fragment(rng, key="k1")
    emb = vectors(rng, len(frag.nodes))
    stored = store.add_fragment(frag, emb, "v1", "hash1")
    assert stored.map_id == "lab" and stored.session == "robot1" and stored.key == "k1"
    assert stored.node_keys == tuple(frag.node_ids) and len(stored.node_ids) == len(frag.nodes)
    assert stored.num_edges == len(frag.edges) and stored.model_version == "v1" and stored.seq >= 1

    got_stored, got = store.get_fragment(stored.fragment_id)
    assert got_stored == stored
    assert got == frag
    for a, b in zip(got.nodes, frag.nodes):  # bit-identical, same dtypes
        for name in ("points", "colors"):
            x, y = getattr(a, name), getattr(b, name)
            assert (x is None) == (y is None)
            if x is not None:
                assert x.dtype == y.dtype and x.tobytes() == y.tobytes()
        if a.mesh is not None:
            assert a.mesh.vertices.tobytes() == b.mesh.vertices.tobytes() and a.mesh.faces.dtype == np.int32
        assert a.box.center.tobytes() == b.box.center.tobytes() and a.box.yaw == b.box.yaw
    assert got.timestamp == frag.timestamp

    ids, vecs = store.fragment_embeddings(stored.fragment_id, "v1")
    assert ids.dtype == np.int64 and tuple(ids) == stored.node_ids
    assert vecs.dtype == np.float32 and vecs.tobytes() == emb.tobytes()
    assert store.find_by_key("lab", "k1") == stored
    assert store.find_by_key("lab", "nope") is None and store.find_by_key("other", "k1") is None
    with pytest.raises(NotFound):
        store.get_fragment(stored.fragment_id + 1000)
    with pytest.raises(NotFound):
        store.fragment_embeddings(stored.fragment_id, "v2")


def test_duplicate_key_and_atomicity(store):
    rng = np.random.default_rng(2)
    first = store.add_fragment(full_fragment(rng, key="same"), vectors(rng, 4), "v1", "h1")
    seq = store.last_seq()
    with pytest.raises(DuplicateKey) as err:
        store.add_fragment(full_fragment(rng, key="same", session="robot2"), vectors(rng, 4), "v1", "h2")
    assert err.value.existing == first
    # Nothing of the refused upload is visible: no session row, no change, no nodes.
    with store.engine.connect() as conn:
        assert conn.execute(text("SELECT count(*) FROM sessions WHERE name = 'robot2'")).scalar() == 0
        assert conn.execute(text("SELECT count(*) FROM nodes")).scalar() == 4
    assert store.last_seq() == seq
    # The same key in another map, and empty keys, are no duplicates.
    store.add_fragment(full_fragment(rng, key="same", map_id="other"), vectors(rng, 4), "v1", "h1")
    store.add_fragment(full_fragment(rng), vectors(rng, 4), "v1", "h3")
    store.add_fragment(full_fragment(rng), vectors(rng, 4), "v1", "h3")
    assert len(store.list_fragments()) == 4
    with pytest.raises(ValueError, match="embeddings"):
        store.add_fragment(full_fragment(rng), vectors(rng, 3), "v1", "h4")
    assert store.last_seq() == seq + 3


def test_lists(store):
    rng = np.random.default_rng(3)
    a = store.add_fragment(full_fragment(rng, session="r1", n=3), vectors(rng, 3), "v1", "x")
    b = store.add_fragment(full_fragment(rng, session="r1", n=5), vectors(rng, 5), "v1", "x")
    c = store.add_fragment(full_fragment(rng, session="r2", n=2), vectors(rng, 2), "v1", "x")
    d = store.add_fragment(full_fragment(rng, map_id="house", session="r9", n=4), vectors(rng, 4), "v1", "x")
    maps = {m.map_id: m for m in store.list_maps()}
    assert list(maps) == ["house", "lab"]
    assert (maps["lab"].num_sessions, maps["lab"].num_fragments, maps["lab"].num_nodes) == (2, 3, 10)
    sessions = store.list_sessions("lab")
    assert [(s.session, s.num_fragments, s.num_nodes) for s in sessions] == [("r1", 2, 8), ("r2", 1, 2)]
    assert sessions[0].first_upload == a.created_at and sessions[0].last_upload == b.created_at
    assert store.list_sessions("nowhere") == []
    assert store.list_fragments() == [a, b, c, d]
    assert store.list_fragments("lab") == [a, b, c]
    assert store.list_fragments("lab", "r1") == [a, b]
    assert store.list_fragments(session="r9") == [d]
    refs = store.node_refs([*b.node_ids, 999_999])
    assert sorted(refs) == sorted(b.node_ids)
    ref = refs[b.node_ids[2]]
    assert (ref.node_key, ref.fragment_id, ref.map_id, ref.session) == (b.node_keys[2], b.fragment_id, "lab", "r1")
    assert store.model_versions() == {"v1": 14}


def test_deletes_write_tombstones(store):
    rng = np.random.default_rng(4)
    a = store.add_fragment(full_fragment(rng, session="r1", key="ka"), vectors(rng, 4), "v1", "x")
    b = store.add_fragment(full_fragment(rng, session="r2"), vectors(rng, 4), "v1", "x")
    c = store.add_fragment(full_fragment(rng, session="r2"), vectors(rng, 4), "v1", "x")
    seq = store.delete_fragment(a.fragment_id)
    assert seq == store.last_seq() > c.seq
    with pytest.raises(NotFound):
        store.get_fragment(a.fragment_id)
    with pytest.raises(NotFound):
        store.delete_fragment(a.fragment_id)
    assert store.find_by_key("lab", "ka") is None  # the key is free again
    assert store.delete_session("lab", "r2") == [b.fragment_id, c.fragment_id]
    with pytest.raises(NotFound):
        store.delete_session("lab", "r2")
    assert store.list_fragments() == [] and store.list_maps() == [] and store.model_versions() == {}
    assert store.node_refs(a.node_ids + b.node_ids) == {}
    with store.engine.connect() as conn:
        for table in ("nodes", "edges", "embeddings", "fragments"):
            assert conn.execute(text(f"SELECT count(*) FROM {table}")).scalar() == 0
    changes = list(store.changes_since(0, "v1"))
    # The adds of deleted fragments carry no vectors any more: only the tombstones replay.
    assert [ch.kind for ch in changes] == ["delete"] * 3
    assert [tuple(ch.node_ids) for ch in changes] == [a.node_ids, b.node_ids, c.node_ids]
    assert all(ch.vectors is None and ch.map_id == "lab" for ch in changes)


def test_changes_since_replay(store):
    rng = np.random.default_rng(5)
    frags = [store.add_fragment(full_fragment(rng, n=3), vectors(rng, 3), "v1", "x") for _ in range(5)]
    store.delete_fragment(frags[1].fragment_id)
    new = vectors(rng, 3)
    seq_re = store.replace_embeddings(frags[2].fragment_id, new, "v2")
    changes = list(store.changes_since(0, "v1"))
    assert [c.seq for c in changes] == sorted(c.seq for c in changes)
    assert [(c.kind, c.seq) for c in changes] == [
        ("add", frags[0].seq), ("add", frags[2].seq), ("add", frags[3].seq), ("add", frags[4].seq),
        ("delete", frags[4].seq + 1)]
    for c in changes[:4]:
        assert c.vectors.shape == (3, D) and c.vectors.dtype == np.float32 and c.node_ids.dtype == np.int64
    # Paging: from a seq, with a limit, up to a watermark.
    assert [c.seq for c in store.changes_since(frags[2].seq, "v1", limit=2)] == [frags[3].seq, frags[4].seq]
    assert [c.seq for c in store.changes_since(0, "v1", upto=frags[2].seq, page=1)] == [frags[0].seq, frags[2].seq]
    v2 = list(store.changes_since(0, "v2"))
    assert [(c.kind, c.seq) for c in v2] == [("delete", frags[4].seq + 1), ("add", seq_re)]
    assert v2[1].vectors.tobytes() == new.tobytes()
    assert store.model_versions() == {"v1": 12, "v2": 3}
    assert store.list_fragments()[1].model_version == "v2"
    with pytest.raises(NotFound):
        store.replace_embeddings(frags[1].fragment_id, new, "v2")
    batches = list(store.iter_embeddings("v1", batch=4))
    ids = np.concatenate([b[0] for b in batches])
    assert sorted(ids.tolist()) == sorted(i for f in (frags[0], frags[2], frags[3], frags[4]) for i in f.node_ids)
    assert all(b[1].shape == (len(b[0]), D) and list(b[2]) == ["lab"] * len(b[0]) for b in batches)
    assert [len(b[0]) for b in batches] == [6, 6]  # fragments of 3 nodes, a batch once >= 4


def test_sequence_monotonic_under_concurrent_writers(store):
    """8 writer threads and one replaying reader: every seq distinct, and the reader, always
    reading up to last_seq(), never skips a change (commit order equals seq order)."""
    per_thread, threads = 6, 8
    results: list[list] = [[] for _ in range(threads)]
    errors: list[BaseException] = []
    done = threading.Event()
    seen: list[int] = []
    live: set[int] = set()  # node ids, as a replica replaying the log would hold them

    def writer(t: int) -> None:
        rng = np.random.default_rng(100 + t)
        try:
            for i in range(per_thread):
                frag = full_fragment(rng, session=f"robot{t}", key=f"t{t}-{i}", n=2)
                results[t].append(store.add_fragment(frag, vectors(rng, 2), "v1", "x"))
                if i == 2:
                    store.delete_fragment(results[t][0].fragment_id)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    def reader() -> None:
        cursor = 0
        while True:
            finished = done.is_set()
            target = store.last_seq()
            for change in store.changes_since(cursor, "v1", upto=target):
                seen.append(change.seq)
                if change.kind == "add":
                    live.update(change.node_ids.tolist())
                else:
                    live.difference_update(change.node_ids.tolist())
            cursor = target
            if finished:
                return

    workers = [threading.Thread(target=writer, args=(t,)) for t in range(threads)]
    watcher = threading.Thread(target=reader)
    watcher.start()
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    done.set()
    watcher.join()
    assert not errors, errors
    seqs = [s.seq for r in results for s in r]
    assert len(set(seqs)) == threads * per_thread
    for r in results:  # monotonic within each writer
        assert [s.seq for s in r] == sorted(s.seq for s in r)
    assert store.last_seq() == threads * (per_thread + 1)
    assert seen == sorted(seen) and len(set(seen)) == len(seen)
    assert set(c.seq for c in store.changes_since(0, "v1")) <= set(seen)
    stored = store.list_fragments()
    assert len(stored) == threads * (per_thread - 1)
    assert live == {i for f in stored for i in f.node_ids}


def test_sqlite_file_settings_and_reopen(tmp_path):
    url = Store.sqlite_url(tmp_path / "data")
    with pytest.raises(StoreError, match="no store"):
        Store.open(url, create=False)
    st = Store.open(url)
    rng = np.random.default_rng(6)
    stored = st.add_fragment(full_fragment(rng, key="k"), vectors(rng, 4), "v1", "x")
    store_id = st.store_id
    with st.engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # FULL
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
    st.close()
    again = Store.open(url, create=False)  # migrating an up-to-date store changes nothing
    assert again.store_id == store_id and again.find_by_key("lab", "k") == stored
    again.close()
    with pytest.raises(StoreError):
        Store.open("mysql://nobody@nowhere/db")
    with pytest.raises(StoreError):
        Store.open("sqlite://")


def test_concurrent_uploads_of_one_key_store_it_once(store):
    """8 threads race the same key: one wins, every other gets DuplicateKey naming the winner."""
    outcomes: list[object] = []
    barrier = threading.Barrier(8)

    def race(t: int) -> None:
        rng = np.random.default_rng(200 + t)
        frag = full_fragment(rng, key="contested", session=f"robot{t}", n=2)
        barrier.wait()
        try:
            outcomes.append(store.add_fragment(frag, vectors(rng, 2), "v1", f"h{t}"))
        except DuplicateKey as exc:
            outcomes.append(exc)

    threads = [threading.Thread(target=race, args=(t,)) for t in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    won = [o for o in outcomes if not isinstance(o, DuplicateKey)]
    assert len(outcomes) == 8 and len(won) == 1
    assert all(o.existing == won[0] for o in outcomes if isinstance(o, DuplicateKey))
    assert store.list_fragments() == won and store.last_seq() == won[0].seq


def test_empty_fragment_round_trips(store):
    empty = Fragment(nodes=(), map_id="lab", session="r1", key="nothing-seen")
    stored = store.add_fragment(empty, np.zeros((0, D), np.float32), "v1", "h")
    assert stored.node_ids == () and store.get_fragment(stored.fragment_id)[1] == empty
    ids, vecs = store.fragment_embeddings(stored.fragment_id, "v1")
    assert ids.shape == (0,) and vecs.shape == (0, D)
    assert [c.node_ids.size for c in store.changes_since(0, "v1")] == [0]


def test_migrations_match_the_models(store):
    """Alembic's head schema equals the ORM's tables (a models.py change without a migration fails)."""
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    from sgalign_server.store.models import Base

    with store.engine.connect() as conn:
        diffs = compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True}), Base.metadata)

    def table_of(diff) -> str:  # noqa: ANN001 - an alembic diff tuple
        obj = diff[1]
        return getattr(obj, "name", "") if diff[0] == "remove_table" else getattr(getattr(obj, "table", None), "name", "")

    # Tables whose ORM module this test run did not import are not the models' business.
    diffs = [d for d in diffs if not (isinstance(d, tuple) and d[0] in ("remove_table", "remove_index")
                                      and table_of(d) not in Base.metadata.tables)]
    assert diffs == []


def test_merge_records_round_trip_replace_and_go_with_their_fragment(store):
    rng = np.random.default_rng(7)
    a = store.add_fragment(full_fragment(rng), vectors(rng, 4), "v1", "h1")
    b = store.add_fragment(full_fragment(rng, session="robot2"), vectors(rng, 4), "v1", "h2")
    other = store.add_fragment(full_fragment(rng, map_id="hall"), vectors(rng, 4), "v1", "h3")
    assert store.put_merge_record(b.fragment_id, 0, "fp", b"second")
    assert store.put_merge_record(a.fragment_id, 1, "fp", b"first")
    assert store.put_merge_record(other.fragment_id, 0, "fp", b"hall")
    assert store.put_merge_record(a.fragment_id, 2, "fp", b"first again")  # replaced, not duplicated
    assert store.merge_records("lab", "fp") == [(b.fragment_id, 0, b"second"), (a.fragment_id, 2, b"first again")]
    assert store.merge_records("lab", "other fingerprint") == []
    assert store.merge_records("nowhere", "fp") == []
    store.delete_fragment(b.fragment_id)
    assert store.merge_records("lab", "fp") == [(a.fragment_id, 2, b"first again")]
    assert not store.put_merge_record(b.fragment_id, 3, "fp", b"too late")  # deleted meanwhile: nothing written
    assert store.merge_records("lab", "fp") == [(a.fragment_id, 2, b"first again")]
    store.delete_session("hall", "robot1")
    assert store.merge_records("hall", "fp") == []
    # the relaxed commit leaves the connection's durability as it was (SQLite: synchronous=FULL = 2)
    if store.dialect == "sqlite":
        with store.engine.connect() as conn:
            for _ in range(3):
                assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 2
