"""Bulk insert (``Store.add_fragments``) and group commit of concurrent ``add_fragment`` calls,
against a real SQLite file and the real PostgreSQL server."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from sqlalchemy import event, text

from sgalign_server.store import DuplicateKey, Store
from test_store import D, full_fragment, vectors


def _counts(store: Store) -> dict[str, int]:
    with store.engine.connect() as conn:
        return {t: int(conn.execute(text(f"SELECT count(*) FROM {t}")).scalar())
                for t in ("maps", "sessions", "fragments", "nodes", "edges", "embeddings", "changes")}


def _count_commits(store: Store) -> list[int]:
    commits = [0]

    @event.listens_for(store.engine, "commit")
    def _on_commit(_conn) -> None:  # noqa: ANN001
        commits[0] += 1

    return commits


def _reopen(store: Store, url: str) -> Store:
    store.close()
    return Store.open(url, create=False)


def _url(store: Store) -> str:
    return store.engine.url.render_as_string(hide_password=False)


def test_add_fragments_is_one_transaction_and_round_trips(store):
    rng = np.random.default_rng(11)
    items = [(full_fragment(rng, session=f"r{i % 3}", key=f"k{i}" if i % 2 else "", n=2 + i % 4),
              None, f"h{i}") for i in range(12)]
    items = [(f, vectors(rng, len(f.nodes)), h) for f, _, h in items]
    commits = _count_commits(store)
    stored = store.add_fragments(items, "v1")
    assert commits[0] == 1  # one transaction (one fsync) for all twelve
    assert [s.seq for s in stored] == list(range(1, 13)) and store.last_seq() == 12
    assert len({s.fragment_id for s in stored}) == 12
    url = _url(store)
    again = _reopen(store, url)
    try:
        for (frag, vecs, h), s in zip(items, stored):
            got_stored, got = again.get_fragment(s.fragment_id)
            assert got_stored == s and got == frag and s.content_hash == h
            assert s.node_keys == tuple(frag.node_ids)
            ids, got_vecs = again.fragment_embeddings(s.fragment_id, "v1")
            assert tuple(ids) == s.node_ids and got_vecs.tobytes() == vecs.tobytes()
        changes = list(again.changes_since(0, "v1"))
        assert [c.seq for c in changes] == [s.seq for s in stored]
        assert [tuple(c.node_ids) for c in changes] == [s.node_ids for s in stored]
        assert again.find_by_key("lab", "k3") == stored[3]
        assert again.add_fragments([], "v1") == []
    finally:
        again.close()


def test_add_fragments_idempotent_by_key_and_atomic(store):
    rng = np.random.default_rng(12)
    a = full_fragment(rng, key="a")
    first = store.add_fragments([(a, vectors(rng, 4), "ha")], "v1")[0]
    before, seq = _counts(store), store.last_seq()

    # Same key + same content: the original, nothing written; within the batch too.
    b = full_fragment(rng, key="b")
    out = store.add_fragments([(a, vectors(rng, 4), "ha"), (b, vectors(rng, 4), "hb"),
                               (b, vectors(rng, 4), "hb")], "v1")
    assert out[0] == first and out[1] == out[2] and out[1].key == "b" and out[1].seq == seq + 1
    assert _counts(store)["fragments"] == before["fragments"] + 1
    before, seq = _counts(store), store.last_seq()

    # Same key, other content (stored earlier, or earlier in the same batch): nothing of the call is stored.
    c = full_fragment(rng, key="c", session="new-session")
    with pytest.raises(DuplicateKey) as err:
        store.add_fragments([(c, vectors(rng, 4), "hc"), (full_fragment(rng, key="a"), vectors(rng, 4), "other")], "v1")
    assert err.value.existing == first
    with pytest.raises(DuplicateKey) as err:
        store.add_fragments([(c, vectors(rng, 4), "hc"), (c, vectors(rng, 4), "hc2")], "v1")
    assert err.value.existing.key == "c" and err.value.existing.content_hash == "hc"
    # Bad embeddings are refused before anything is written.
    with pytest.raises(ValueError, match="embeddings"):
        store.add_fragments([(c, vectors(rng, 4), "hc"), (c, vectors(rng, 3), "hc")], "v1")
    bad = vectors(rng, 4)
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        store.add_fragments([(c, bad, "hc")], "v1")
    assert _counts(store) == before and store.last_seq() == seq
    assert store.find_by_key("lab", "c") is None and [s.session for s in store.list_sessions("lab")] == ["robot1"]
    # The same key in another map is no duplicate.
    other = store.add_fragments([(full_fragment(rng, key="a", map_id="house"), vectors(rng, 4), "zz")], "v1")[0]
    assert other.map_id == "house" and other.fragment_id != first.fragment_id


def test_group_commit_batches_concurrent_uploads_and_keeps_them_all(store):
    """16 concurrent add_fragment calls while the first commit is held back: the other 15 share
    the next transaction; every acknowledged fragment is stored exactly once and is there after
    the store is closed and opened again."""
    threads, url = 16, _url(store)
    group = store._group
    assert group is not None
    release_first = threading.Event()
    held = [False]

    @event.listens_for(store.engine, "commit")
    def _hold_first_commit(_conn) -> None:  # noqa: ANN001 - runs in the leader, before COMMIT
        if not held[0]:
            held[0] = True
            release_first.wait(timeout=30)

    fragments = [full_fragment(np.random.default_rng(300 + t), session=f"robot{t % 4}", key=f"u{t}", n=3)
                 for t in range(threads)]
    embeddings = [vectors(np.random.default_rng(400 + t), 3) for t in range(threads)]
    acked: dict[int, object] = {}
    errors: list[BaseException] = []

    def upload(t: int) -> None:
        try:
            acked[t] = store.add_fragment(fragments[t], embeddings[t], "v1", f"h{t}")
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    workers = [threading.Thread(target=upload, args=(t,)) for t in range(threads)]
    workers[0].start()
    deadline = time.monotonic() + 20
    while not held[0] and time.monotonic() < deadline:  # the first upload is committing alone
        time.sleep(0.005)
    for w in workers[1:]:
        w.start()
    while len(group._queue) < threads - 1 and time.monotonic() < deadline:
        time.sleep(0.005)
    assert not acked  # nothing acknowledged before its commit
    commits_before = group.commits
    release_first.set()
    for w in workers:
        w.join(timeout=60)
    assert not errors, errors
    assert sorted(acked) == list(range(threads))
    assert group.commits - commits_before == 2  # the held one, then one for the 15 queued behind it
    assert group.items >= threads
    seqs = sorted(s.seq for s in acked.values())
    assert seqs == list(range(seqs[0], seqs[0] + threads))

    again = _reopen(store, url)
    try:
        stored = again.list_fragments()
        assert sorted(s.key for s in stored) == sorted(f"u{t}" for t in range(threads))  # exactly once each
        for t, s in acked.items():
            got_stored, got = again.get_fragment(s.fragment_id)
            assert got_stored == s and got == fragments[t]
            assert again.fragment_embeddings(s.fragment_id, "v1")[1].tobytes() == embeddings[t].tobytes()
        assert again.last_seq() == seqs[-1]
        assert [c.seq for c in again.changes_since(0, "v1")] == sorted(s.seq for s in stored)
    finally:
        again.close()


def test_group_commit_same_key_within_one_batch(store):
    """Concurrent uploads that land in one transaction with one key: the first stores it, the
    others get DuplicateKey naming it (the server then compares content hashes)."""
    release = threading.Event()
    held = [False]

    @event.listens_for(store.engine, "commit")
    def _hold_first_commit(_conn) -> None:  # noqa: ANN001
        if not held[0]:
            held[0] = True
            release.wait(timeout=30)

    rng = np.random.default_rng(13)
    blocker = threading.Thread(target=store.add_fragment,
                               args=(full_fragment(rng, key="first"), vectors(rng, 4), "v1", "x"))
    blocker.start()
    deadline = time.monotonic() + 20
    while not held[0] and time.monotonic() < deadline:
        time.sleep(0.005)
    outcomes: list[object] = []

    def race(t: int) -> None:
        r = np.random.default_rng(500 + t)
        try:
            outcomes.append(store.add_fragment(full_fragment(r, key="contested", session=f"s{t}", n=2),
                                               vectors(r, 2), "v1", f"h{t}"))
        except DuplicateKey as exc:
            outcomes.append(exc)

    racers = [threading.Thread(target=race, args=(t,)) for t in range(6)]
    for r in racers:
        r.start()
    while len(store._group._queue) < 6 and time.monotonic() < deadline:
        time.sleep(0.005)
    release.set()
    for r in [blocker, *racers]:
        r.join(timeout=60)
    won = [o for o in outcomes if not isinstance(o, DuplicateKey)]
    assert len(outcomes) == 6 and len(won) == 1
    assert all(o.existing == won[0] for o in outcomes if isinstance(o, DuplicateKey))
    assert [f.key for f in store.list_fragments()] == ["first", "contested"]
    # The refused uploads left no session rows behind.
    assert [s.session for s in store.list_sessions("lab")] == sorted(["robot1", won[0].session])


def test_two_stores_on_one_database_race_a_key(store):
    """Two Store objects on one database (two server processes' worth), each group-committing:
    one fragment per key, whatever interleaving (on PostgreSQL the loser's batch hits the unique
    index, is rolled back and retried)."""
    other = Store.open(_url(store))
    try:
        outcomes: list[object] = []
        barrier = threading.Barrier(8)

        def race(t: int) -> None:
            st = store if t % 2 else other
            r = np.random.default_rng(600 + t)
            barrier.wait()
            for j in range(3):
                frag = full_fragment(r, key=f"k{j}", session=f"s{t}", n=2)
                try:
                    outcomes.append(st.add_fragment(frag, vectors(r, 2), "v1", f"h{t}-{j}"))
                except DuplicateKey as exc:
                    outcomes.append(exc)
                # an unkeyed fragment in the same batches is never lost to a neighbour's conflict
                outcomes.append(st.add_fragment(full_fragment(r, session=f"s{t}", n=2), vectors(r, 2), "v1", "free"))

        workers = [threading.Thread(target=race, args=(t,)) for t in range(8)]
        for w in workers:
            w.start()
        for w in workers:
            w.join(timeout=120)
        assert len(outcomes) == 8 * 6
        won = [o for o in outcomes if not isinstance(o, DuplicateKey)]
        keyed = [o for o in won if o.key]
        assert sorted(o.key for o in keyed) == ["k0", "k1", "k2"]
        assert all(o.existing in keyed for o in outcomes if isinstance(o, DuplicateKey))
        stored = store.list_fragments()
        assert sorted(s.fragment_id for s in stored) == sorted(o.fragment_id for o in won)
        assert len(stored) == 3 + 8 * 3
        assert sorted(s.seq for s in stored) == [c.seq for c in store.changes_since(0, "v1")]
    finally:
        other.close()


def test_group_commit_off_is_one_transaction_per_call(tmp_path):
    store = Store.open(Store.sqlite_url(tmp_path), group_commit=False)
    try:
        commits = _count_commits(store)
        rng = np.random.default_rng(14)
        a = store.add_fragment(full_fragment(rng, key="k"), vectors(rng, 4), "v1", "x")
        with pytest.raises(DuplicateKey) as err:
            store.add_fragment(full_fragment(rng, key="k"), vectors(rng, 4), "v1", "x")
        assert err.value.existing == a and commits[0] == 2  # one transaction per call
        assert store.get_fragment(a.fragment_id)[0] == a and D == 16
    finally:
        store.close()


def test_before_commit_runs_inside_the_transaction(store):
    """add_fragment's hook sees the fragment's ids while no other connection sees it committed yet."""
    rng = np.random.default_rng(15)
    seen: list[tuple] = []

    def hook(stored) -> None:  # noqa: ANN001
        seen.append((stored, store.find_by_key("lab", "hooked"), store.last_seq()))

    stored = store.add_fragment(full_fragment(rng, key="hooked"), vectors(rng, 4), "v1", "x", before_commit=hook)
    assert len(seen) == 1
    in_hook, visible, seq = seen[0]
    assert in_hook == stored and visible is None and seq == stored.seq - 1
    assert store.find_by_key("lab", "hooked") == stored

    def refuse(_stored) -> None:  # noqa: ANN001
        raise RuntimeError("no")

    with pytest.raises(RuntimeError, match="no"):
        store.add_fragment(full_fragment(rng, key="refused"), vectors(rng, 4), "v1", "x", before_commit=refuse)
    assert store.find_by_key("lab", "refused") is None and store.last_seq() == stored.seq
