"""The index as a cache of the store: sync, snapshot + replay, rebuild on a bad snapshot
(SQLite file and the real PostgreSQL)."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from sgalign_client.fragment import Box, Fragment, Node
from sgalign_server.index import FaissIndex
from sgalign_server.store import Store

D = 16


def upload(store: Store, rng: np.random.Generator, map_id: str, session: str, n: int = 5, version: str = "v1"):
    nodes = tuple(Node(id=f"n{i}", box=Box(center=rng.normal(size=3), size=[1, 1, 1]), caption=f"thing {i}")
                  for i in range(n))
    frag = Fragment(nodes=nodes, map_id=map_id, session=session)
    vecs = rng.normal(size=(n, D)).astype(np.float32)
    return store.add_fragment(frag, vecs / np.linalg.norm(vecs, axis=1, keepdims=True), version, "h")


def store_contents(store: Store, map_id: str, version: str = "v1") -> tuple[np.ndarray, np.ndarray]:
    parts = list(store.iter_embeddings(version, map_id=map_id))
    if not parts:
        return np.zeros(0, np.int64), np.zeros((0, D), np.float32)
    ids = np.concatenate([p[0] for p in parts])
    vecs = np.concatenate([p[1] for p in parts])
    order = np.argsort(ids)
    return ids[order], vecs[order]


def assert_mirrors(index: FaissIndex, store: Store) -> None:
    """Row for row: the index holds exactly the store's vectors of its model version."""
    maps = sorted({m.map_id for m in store.list_maps()})
    assert index.map_ids() == [m for m in maps if index.count(m)]
    for map_id in maps:
        want_ids, want_vecs = store_contents(store, map_id, index.model_version)
        got_ids, got_vecs = index.contents(map_id)
        np.testing.assert_array_equal(got_ids, want_ids)
        np.testing.assert_allclose(got_vecs, want_vecs, atol=1e-6)
    assert index.applied_seq == store.last_seq()


def test_sync_follows_adds_deletes_and_reindex(store):
    rng = np.random.default_rng(0)
    index = FaissIndex(D, model_version="v1")
    frags = [upload(store, rng, "lab", f"r{i % 2}") for i in range(6)] + [upload(store, rng, "house", "r0")]
    assert index.sync(store) == 7
    assert_mirrors(index, store)
    assert index.sync(store) == 0  # nothing new
    store.delete_fragment(frags[0].fragment_id)
    store.delete_session("lab", "r1")
    new = rng.normal(size=(5, D)).astype(np.float32)
    store.replace_embeddings(frags[2].fragment_id, new / np.linalg.norm(new, axis=1, keepdims=True), "v1")
    store.replace_embeddings(frags[4].fragment_id, new, "v2")  # another version: not this index's business
    assert index.sync(store) == 1 + 3 + 1
    assert_mirrors(index, store)
    assert len(index) == 3 * 5
    # Search is scoped by map, and by allowed ids (here: one session's nodes).
    q = store.fragment_embeddings(frags[2].fragment_id, "v1")[1]
    sims, ids = index.search(q, 3, map_ids=["lab"])
    np.testing.assert_array_equal(ids[:, 0], frags[2].node_ids)
    refs = store.node_refs(ids[ids >= 0])
    assert {r.map_id for r in refs.values()} == {"lab"}
    house = [i for f in store.list_fragments("house") for i in f.node_ids]
    _, ids = index.search(q, 3, map_ids=["lab", "house"], allowed_ids=np.array(house))
    assert set(ids.ravel()) <= set(house)
    # Replaying everything again (as after a rebuild racing writes) changes nothing.
    index.applied_seq = 0
    index.sync(store)
    assert_mirrors(index, store)


@pytest.mark.parametrize("exact_max", [100_000, 8], ids=["flat", "ivf"])
def test_a_replay_of_an_add_and_its_reembedding_in_one_batch_keeps_one_row_per_node(store, exact_max):
    """A snapshot older than both (a replica, another data dir): the two changes are consecutive
    adds of one map, replayed as one batch; the re-embedding's vectors win."""
    rng = np.random.default_rng(1)
    frag = upload(store, rng, "lab", "r0")
    new = rng.normal(size=(5, D)).astype(np.float32)
    store.replace_embeddings(frag.fragment_id, new / np.linalg.norm(new, axis=1, keepdims=True), "v1")
    upload(store, rng, "lab", "r1")
    index = FaissIndex(D, model_version="v1", exact_max=exact_max, nlist=2, background_retrain=False)
    assert index.sync(store) == 3
    assert_mirrors(index, store)
    assert index.count("lab") == 10
    store.delete_fragment(frag.fragment_id)
    index.sync(store)
    assert_mirrors(index, store)


def test_sync_own_takes_the_callers_vectors_when_its_write_is_next_else_syncs(store):
    rng = np.random.default_rng(1)
    index = FaissIndex(D, model_version="v1")
    upload(store, rng, "lab", "r0")
    index.sync(store)

    def own(stored) -> int:  # noqa: ANN001 - what an upload does right after its commit
        ids, vecs = store.fragment_embeddings(stored.fragment_id, "v1")[:2]
        return index.sync_own(store, stored.seq, stored.map_id, np.asarray(ids), vecs, "v1")

    assert own(upload(store, rng, "lab", "r1")) == 1  # the next change: its vectors go in
    assert_mirrors(index, store)
    late = upload(store, rng, "lab", "r0")
    assert index.sync(store) == 1 and own(late) == 0  # another upload's sync applied it already
    upload(store, rng, "house", "r0")  # a write of someone else in between: a gap, so a full sync
    assert own(upload(store, rng, "lab", "r1")) == 2
    assert_mirrors(index, store)
    other = upload(store, rng, "lab", "r0", version="v2")
    assert index.sync_own(store, other.seq, other.map_id, np.asarray(other.node_ids),
                          np.ones((5, D), np.float32), "v2") == 0  # not this index's version: a sync, which skips it
    assert_mirrors(index, store)


def test_snapshot_then_replay_equals_rebuild(store, tmp_path, caplog):
    rng = np.random.default_rng(1)
    path = tmp_path / "index.snapshot"
    frags = [upload(store, rng, "lab", "r0", n=8) for _ in range(30)]
    index = FaissIndex.open(store, path, D, "v1", exact_max=100)  # no snapshot yet: rebuilt, saved
    assert path.exists() and index.kind("lab") == "ivf" and len(index) == 240
    assert_mirrors(index, store)
    # Writes after the snapshot: the next start loads it and replays only those.
    store.delete_fragment(frags[3].fragment_id)
    upload(store, rng, "lab", "r1", n=8)
    upload(store, rng, "yard", "r1", n=8)
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="sgalign_server.index.faiss_index"):
        reopened = FaissIndex.open(store, path, D, "v1", exact_max=100)
    assert [r.message.split(":")[0] for r in caplog.records] == [f"index loaded from {path} and replayed 3 changes to seq 33"]
    assert_mirrors(reopened, store)
    fresh = FaissIndex(D, model_version="v1", exact_max=100)
    fresh.rebuild(store)
    assert_mirrors(fresh, store)
    q = store.fragment_embeddings(frags[5].fragment_id, "v1")[1]
    for maps in (["lab"], ["yard"], ["lab", "yard"]):
        a, b = reopened.search(q, 5, map_ids=maps), fresh.search(q, 5, map_ids=maps)
        np.testing.assert_array_equal(a[1], b[1])
        np.testing.assert_allclose(a[0], b[0], atol=1e-6)


def test_bad_snapshots_are_detected_and_rebuilt(store, tmp_path, caplog):
    rng = np.random.default_rng(2)
    for _ in range(4):
        upload(store, rng, "lab", "r0")
    path = tmp_path / "index.snapshot"
    FaissIndex.open(store, path, D, "v1").save(path)
    good = path.read_bytes()

    def reopen(reason: str, **kwargs) -> FaissIndex:
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="sgalign_server.index.faiss_index"):
            index = FaissIndex.open(store, path, kwargs.pop("dim", D), kwargs.pop("version", "v1"))
        assert any("rebuilding the index" in r.message and reason in r.message for r in caplog.records), \
            [r.message for r in caplog.records]
        assert_mirrors(index, store)
        return index

    corrupted = bytearray(good)
    corrupted[-100] ^= 0x01
    path.write_bytes(bytes(corrupted))
    reopen("checksum")
    assert path.read_bytes() != bytes(corrupted)  # the rebuilt index was saved over it
    path.write_bytes(good[: len(good) // 3])
    reopen("checksum")
    path.unlink()
    reopen("no snapshot")
    path.write_bytes(good)
    reopen("serving model", version="v2")  # another model version is never mixed in
    # A snapshot of another database (e.g. a store restored elsewhere) is never replayed here.
    other_url = Store.sqlite_url(tmp_path / "other")
    other = Store.open(other_url)
    upload(other, rng, "lab", "r0")
    FaissIndex.open(other, path, D, "v1")
    other.close()
    reopen("another database")
    # A snapshot ahead of the store (the store went back in time) cannot be trusted either.
    index = FaissIndex.open(store, path, D, "v1")
    index.applied_seq = store.last_seq() + 10
    index.save(path)
    reopen("ahead of the store")
