"""The Milvus backend (index/milvus_index.py) against Milvus Lite, through the cases the FAISS
index passes (tests/unit/test_faiss_index.py, tests/integration/test_index.py): results equal
brute force up to ties, upserts, normalisation and bad input, scoping by map and allowed ids
with padding, following the store's adds/deletes/reindex row for row, and resuming from its
recorded progress after a restart (rebuilding for another model version). Skipped when the
optional ``milvus`` extra (pymilvus + milvus-lite) is not installed."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pymilvus", reason="the Milvus backend needs the 'milvus' extra (pymilvus)")
pytest.importorskip("milvus_lite", reason="Milvus Lite (the 'milvus' extra) is not installed")

from sgalign_client.fragment import Box, Fragment, Node  # noqa: E402
from sgalign_server.index.interface import VectorIndex  # noqa: E402
from sgalign_server.index.milvus_index import MilvusIndex  # noqa: E402
from sgalign_server.store import Store  # noqa: E402

D = 16


def unit(rng: np.random.Generator, n: int, d: int = D) -> np.ndarray:
    v = rng.normal(size=(n, d)).astype(np.float32)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def brute_force(queries: np.ndarray, ids: np.ndarray, vecs: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    sims = queries @ vecs.T
    order = np.argsort(-sims, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(sims, order, axis=1), ids[order]


def assert_same_neighbours(got, want) -> None:  # noqa: ANN001
    np.testing.assert_allclose(got[0], want[0], rtol=0, atol=1e-5)
    for row_got, row_want, sims in zip(got[1], want[1], want[0]):
        distinct = np.r_[True, np.abs(np.diff(sims)) > 1e-5] & np.r_[np.abs(np.diff(sims)) > 1e-5, True]
        np.testing.assert_array_equal(row_got[distinct], row_want[distinct])


@pytest.fixture(scope="module")
def lite_dir(tmp_path_factory):  # noqa: ANN001, ANN201
    return tmp_path_factory.mktemp("milvus")


def test_search_upsert_scoping_and_padding_equal_brute_force(lite_dir) -> None:
    rng = np.random.default_rng(0)
    index = MilvusIndex(str(lite_dir / "a.db"), D, model_version="v1")
    try:
        assert isinstance(index, VectorIndex)
        ida, idb = rng.permutation(5000)[:300].astype(np.int64), np.arange(10_000, 10_150, dtype=np.int64)
        va, vb = unit(rng, 300), unit(rng, 150)
        index.add("a", ida[:200], 3.0 * va[:200])  # unnormalised input is normalised
        index.add("a", ida[200:], va[200:])
        index.add("b", idb, vb)
        index.remove("a", ida[:50])
        index.remove("a", np.array([987_654_321]))  # absent: ignored
        assert index.count("a") == 250 and len(index) == 400 and index.map_ids() == ["a", "b"]
        q = unit(rng, 5)
        assert_same_neighbours(index.search(q, 8, map_ids=["a"]), brute_force(q, ida[50:], va[50:], 8))
        both = index.search(q, 8, map_ids=["b", "a"])
        assert_same_neighbours(both, brute_force(q, np.r_[ida[50:], idb], np.r_[va[50:], vb], 8))
        index.add("a", ida[50:60], va[:10])  # upsert: replaced, never duplicated
        assert index.count("a") == 250
        want = va[50:].copy()
        want[:10] = va[:10]
        assert_same_neighbours(index.search(q, 8, map_ids=["a"]), brute_force(q, ida[50:], want, 8))
        allowed = np.r_[ida[50::7], idb[:20], 999_999]
        keep = np.isin(np.r_[ida[50:], idb], allowed)
        got = index.search(q, 8, map_ids=["a", "b"], allowed_ids=allowed)
        assert_same_neighbours(got, brute_force(q, np.r_[ida[50:], idb][keep], np.r_[want, vb][keep], 8))
        sims, ids = index.search(q, 8, map_ids=["a"], allowed_ids=np.array([ida[60], ida[61]]))
        assert (ids[:, 2:] == -1).all() and np.isneginf(sims[:, 2:]).all()
        assert (index.search(q, 4, map_ids=["nowhere"])[1] == -1).all()
        assert index.search(q, 4, map_ids=["a"], allowed_ids=np.array([], np.int64))[1].max() == -1
        with pytest.raises(ValueError, match="NaN"):
            index.add("a", np.arange(1), np.full((1, D), np.nan, np.float32))
        with pytest.raises(ValueError, match="node_ids"):
            index.add("a", np.arange(3), va[:2])
        with pytest.raises(ValueError, match="k"):
            index.search(q, 0, map_ids=["a"])
        with pytest.raises(TypeError):
            index.search(q, 1, map_ids="a")
        got_ids, got_vecs = index.contents("b")
        np.testing.assert_array_equal(got_ids, idb)
        np.testing.assert_allclose(got_vecs, vb, atol=1e-6)
        index.remove("b", idb)
        assert index.map_ids() == ["a"] and index.count("b") == 0
    finally:
        index.close()


def _upload(store: Store, rng: np.random.Generator, map_id: str, session: str, n: int = 5):  # noqa: ANN202
    nodes = tuple(Node(id=f"n{i}", box=Box(center=rng.normal(size=3), size=[1, 1, 1]), caption=f"thing {i}")
                  for i in range(n))
    return store.add_fragment(Fragment(nodes=nodes, map_id=map_id, session=session), unit(rng, n), "v1", "h")


def _assert_mirrors(index: MilvusIndex, store: Store) -> None:
    for m in sorted({m.map_id for m in store.list_maps()}):
        parts = list(store.iter_embeddings(index.model_version, map_id=m))
        ids = np.concatenate([p[0] for p in parts])
        vecs = np.concatenate([p[1] for p in parts])
        order = np.argsort(ids)
        got_ids, got_vecs = index.contents(m)
        np.testing.assert_array_equal(got_ids, ids[order])
        np.testing.assert_allclose(got_vecs, vecs[order], atol=1e-6)
    assert index.applied_seq == store.last_seq()


def test_follows_the_store_and_resumes_after_restart(tmp_path, caplog) -> None:
    rng = np.random.default_rng(1)
    store = Store.open(Store.sqlite_url(tmp_path))
    uri = str(tmp_path / "milvus.db")
    try:
        frags = [_upload(store, rng, "lab", f"r{i % 2}") for i in range(4)] + [_upload(store, rng, "house", "r0")]
        index = MilvusIndex.open(store, uri, D, "v1")  # nothing recorded: rebuilt
        _assert_mirrors(index, store)
        store.delete_fragment(frags[0].fragment_id)
        store.delete_session("lab", "r1")
        store.replace_embeddings(frags[2].fragment_id, unit(rng, 5), "v1")
        assert index.sync(store) == 1 + 2 + 1
        _assert_mirrors(index, store)
        assert index.count("lab") == 5 and index.count("house") == 5
        index.save()
        index.close()
        _upload(store, rng, "lab", "r3")
        caplog.clear()
        with caplog.at_level("INFO"):
            index = MilvusIndex.open(store, uri, D, "v1")  # resumes: replays one change
        assert "replayed 1 changes" in caplog.text
        _assert_mirrors(index, store)
        index.close()
        with caplog.at_level("WARNING"):
            other = MilvusIndex.open(store, uri, D, "v2")  # another model: rebuilt, empty for v2
        assert "rebuilding the Milvus index" in caplog.text and len(other) == 0
        other.close()
    finally:
        store.close()


def test_server_on_the_milvus_backend_answers_as_on_faiss(tmp_path) -> None:
    from sgalign_server.matching.baseline import BaselineEncoder
    from sgalign_server.service.app import create_server
    from sgalign_server.service.settings import Settings
    from sgalign_server.workload import synthetic_fragment
    from sgalign_client.client import MapClient

    def answers(backend: str) -> list:
        settings = Settings(data_dir=tmp_path / backend, port=0, workers=2, model="baseline", index_backend=backend)
        server, port = create_server(settings, encoder=BaselineEncoder())
        server.start()
        try:
            with MapClient(f"127.0.0.1:{port}", timeout=20) as c:
                ids = [c.upload(synthetic_fragment(i, map_id="lab", session="r")).fragment.fragment_id for i in range(3)]
                return [[(r.node_key, [(m.node_id, round(m.similarity, 4)) for m in r.matches])
                         for r in c.match(i, top_k=2).nodes] for i in ids]
        finally:
            server.stop(grace=1)

    assert answers("milvus") == answers("faiss")
