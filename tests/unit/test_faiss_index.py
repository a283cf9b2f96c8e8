"""The FAISS index on its own: results equal brute-force numpy, scoping, exact -> IVF, snapshots."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from sgalign_server.index import FaissIndex, SnapshotError, VectorIndex

D = 32


def unit(rng: np.random.Generator, n: int, d: int = D) -> np.ndarray:
    v = rng.normal(size=(n, d)).astype(np.float32)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def clustered(rng: np.random.Generator, n: int, clusters: int = 40, spread: float = 0.35) -> np.ndarray:
    centres = unit(rng, clusters)
    v = centres[rng.integers(0, clusters, n)] + spread * rng.normal(size=(n, D)).astype(np.float32) / np.sqrt(D)
    return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


def brute_force(queries: np.ndarray, ids: np.ndarray, vecs: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    sims = queries @ vecs.T  # (Q, N)
    order = np.argsort(-sims, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(sims, order, axis=1), ids[order]


def assert_same_neighbours(got: tuple[np.ndarray, np.ndarray], want: tuple[np.ndarray, np.ndarray]) -> None:
    """Same similarities (to float error) and the same ids up to ties."""
    np.testing.assert_allclose(got[0], want[0], rtol=0, atol=1e-5)
    for row_got, row_want, sims in zip(got[1], want[1], want[0]):
        distinct = np.r_[True, np.abs(np.diff(sims)) > 1e-5] & np.r_[np.abs(np.diff(sims)) > 1e-5, True]
        np.testing.assert_array_equal(row_got[distinct], row_want[distinct])


def test_add_remove_search_equals_brute_force():
    rng = np.random.default_rng(0)
    index = FaissIndex(D, model_version="v1")
    assert isinstance(index, VectorIndex)
    ids = rng.permutation(10_000)[:600].astype(np.int64)
    vecs = unit(rng, 600)
    index.add("lab", ids[:400], vecs[:400])
    index.add("lab", ids[400:], vecs[400:])
    index.remove("lab", ids[:100])
    index.remove("lab", np.array([123_456_789]))  # absent: ignored
    assert len(index) == 500 and index.count("lab") == 500 and index.kind("lab") == "exact"
    q = unit(rng, 7)
    assert_same_neighbours(index.search(q, 10, map_ids=["lab"]), brute_force(q, ids[100:], vecs[100:], 10))
    # Upsert: re-adding an id replaces its vector, never duplicates it.
    index.add("lab", ids[100:110], vecs[:10])
    assert len(index) == 500
    want_vecs = vecs[100:].copy()
    want_vecs[:10] = vecs[:10]
    assert_same_neighbours(index.search(q, 10, map_ids=["lab"]), brute_force(q, ids[100:], want_vecs, 10))
    got_ids, got_vecs = index.contents("lab")
    np.testing.assert_array_equal(got_ids, np.sort(ids[100:]))


def test_exact_search_of_several_queries_takes_the_blas_product_and_agrees_with_one_at_a_time():
    """FAISS 1.16 scans one query at a time below queries x D = 128,000 (a 30-node query at D = 512
    6x slower than one BLAS product); the index lowers that switch to BLAS_MIN_QUERIES x D. Both
    paths give the same neighbours, so a search answers the same whatever its batch size."""
    import faiss

    from sgalign_server.index.faiss_index import BLAS_MIN_QUERIES

    rng = np.random.default_rng(3)
    index = FaissIndex(512, model_version="v1")
    assert faiss.cvar.distance_compute_blas_threshold <= BLAS_MIN_QUERIES * 512
    ids = np.arange(2_000, dtype=np.int64)
    vecs = unit(rng, 2_000, 512)
    index.add("lab", ids, vecs)
    q = unit(rng, 30, 512)
    batch = index.search(q, 10, map_ids=["lab"])  # 30 x 512 >= the threshold: BLAS
    one_by_one = [index.search(q[i:i + 1], 10, map_ids=["lab"]) for i in range(len(q))]  # the scan
    assert_same_neighbours(batch, brute_force(q, ids, vecs, 10))
    assert_same_neighbours(batch, (np.concatenate([s for s, _ in one_by_one]), np.concatenate([i for _, i in one_by_one])))


def test_unnormalised_input_is_normalised_and_bad_input_refused():
    rng = np.random.default_rng(1)
    index = FaissIndex(D)
    v = unit(rng, 20)
    index.add("m", np.arange(20), 3.0 * v)
    sims, ids = index.search(5.0 * v[:2], 1, map_ids=["m"])
    np.testing.assert_allclose(sims[:, 0], 1.0, atol=1e-5)
    np.testing.assert_array_equal(ids[:, 0], [0, 1])
    with pytest.raises(ValueError, match="vectors"):
        index.add("m", np.arange(2), np.zeros((2, D + 1), np.float32))
    with pytest.raises(ValueError, match="NaN"):
        index.add("m", np.arange(1), np.full((1, D), np.nan, np.float32))
    with pytest.raises(ValueError, match="node_ids"):
        index.add("m", np.arange(3), v[:2])
    with pytest.raises(ValueError, match="k"):
        index.search(v[:1], 0, map_ids=["m"])
    with pytest.raises(TypeError):
        index.search(v[:1], 1, map_ids="m")


def test_scoping_by_map_and_allowed_ids_and_padding():
    rng = np.random.default_rng(2)
    index = FaissIndex(D)
    va, vb = unit(rng, 300), unit(rng, 200)
    ida, idb = np.arange(300, dtype=np.int64), np.arange(1000, 1200, dtype=np.int64)
    index.add("a", ida, va)
    index.add("b", idb, vb)
    q = unit(rng, 5)
    sims, ids = index.search(q, 8, map_ids=["a"])
    assert (ids < 1000).all()  # never another map's node
    assert_same_neighbours((sims, ids), brute_force(q, ida, va, 8))
    both = index.search(q, 8, map_ids=["b", "a"])
    assert_same_neighbours(both, brute_force(q, np.r_[ida, idb], np.r_[va, vb], 8))
    allowed = np.r_[ida[::7], idb[:30], 999_999]  # an absent id is harmless
    got = index.search(q, 8, map_ids=["a", "b"], allowed_ids=allowed)
    keep = np.isin(np.r_[ida, idb], allowed)
    assert_same_neighbours(got, brute_force(q, np.r_[ida, idb][keep], np.r_[va, vb][keep], 8))
    # Fewer candidates than k: ids -1, similarity -inf.
    sims, ids = index.search(q, 8, map_ids=["a"], allowed_ids=np.array([3, 5]))
    assert (ids[:, 2:] == -1).all() and np.isneginf(sims[:, 2:]).all() and set(ids[:, :2].ravel()) == {3, 5}
    sims, ids = index.search(q, 4, map_ids=["nowhere"])
    assert (ids == -1).all() and np.isneginf(sims).all()
    assert index.search(q, 4, map_ids=["a"], allowed_ids=np.array([], np.int64))[1].max() == -1
    index.remove("b", idb)
    assert index.map_ids() == ["a"] and index.count("b") == 0


def test_switch_to_ivf_above_threshold_keeps_recall():
    rng = np.random.default_rng(3)
    n = 6_000
    vecs = clustered(rng, n)
    ids = np.arange(n, dtype=np.int64) * 3
    index = FaissIndex(D, exact_max=2_000, nprobe=16)
    for start in range(0, n, 1_000):
        index.add("big", ids[start:start + 1_000], vecs[start:start + 1_000])
    index.add("small", ids[:50] + 1, vecs[:50])
    assert index.wait_for_retraining(60)  # the switch to IVF trains in the background
    assert index.kind("big") == "ivf" and index.kind("small") == "exact" and len(index) == n + 50
    q = clustered(np.random.default_rng(4), 100)
    _, got = index.search(q, 10, map_ids=["big"])
    _, want = brute_force(q, ids, vecs, 10)
    recall = np.mean([len(set(g) & set(w)) / 10 for g, w in zip(got, want)])
    assert recall >= 0.95, recall
    # Removing from the IVF shard works and removed ids never come back.
    index.remove("big", ids[:3_000])
    assert index.count("big") == 3_000
    _, got = index.search(q, 10, map_ids=["big"])
    assert not np.isin(got, ids[:3_000]).any()
    # A selective allowed-ids search over IVF is exact over the allowed ids.
    allowed = ids[3_000:3_100]
    got = index.search(q, 5, map_ids=["big"], allowed_ids=allowed)
    assert_same_neighbours(got, brute_force(q, allowed, vecs[3_000:3_100], 5))
    # A broader restriction (a fifth of the map, e.g. some sessions) keeps its recall too.
    allowed = ids[3_000::5]
    _, got = index.search(q, 10, map_ids=["big"], allowed_ids=allowed)
    _, want = brute_force(q, allowed, vecs[3_000::5], 10)
    recall = np.mean([len(set(g) & set(w)) / 10 for g, w in zip(got, want)])
    assert recall >= 0.95, recall


def test_snapshot_round_trip_and_corruption(tmp_path):
    rng = np.random.default_rng(5)
    index = FaissIndex(D, exact_max=1_000, model_version="v7")
    index.add("big", np.arange(2_500), clustered(rng, 2_500))
    index.add("small", np.arange(5_000, 5_100), unit(rng, 100))
    assert index.wait_for_retraining(60)
    index.applied_seq = 42
    path = tmp_path / "index.snapshot"
    index.save(path)
    loaded = FaissIndex.load(path)
    assert (loaded.applied_seq, loaded.model_version, loaded.dim, len(loaded)) == (42, "v7", D, 2_600)
    assert loaded.kind("big") == "ivf" and loaded.kind("small") == "exact"
    q = unit(rng, 6)
    for maps in (["big"], ["small"], ["big", "small"]):
        for a, b in zip(index.search(q, 10, map_ids=maps), loaded.search(q, 10, map_ids=maps)):
            np.testing.assert_array_equal(a, b)
    loaded.remove("big", np.arange(10))  # the loaded IVF still removes by id
    assert loaded.count("big") == 2_490

    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad = tmp_path / "flipped.snapshot"
    bad.write_bytes(bytes(data))
    with pytest.raises(SnapshotError, match="checksum"):
        FaissIndex.load(bad)
    bad.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(SnapshotError):
        FaissIndex.load(bad)
    bad.write_bytes(b"not a snapshot at all" * 10)
    with pytest.raises(SnapshotError, match="magic"):
        FaissIndex.load(bad)
    with pytest.raises(SnapshotError):
        FaissIndex.load(tmp_path / "missing.snapshot")


def test_concurrent_searches_while_writing():
    rng = np.random.default_rng(6)
    index = FaissIndex(D, exact_max=1_500)
    base = clustered(rng, 1_000)
    index.add("m", np.arange(1_000), base)
    errors: list[BaseException] = []
    stop = threading.Event()

    def searcher() -> None:
        q = unit(np.random.default_rng(7), 4)
        try:
            while not stop.is_set():
                sims, ids = index.search(q, 5, map_ids=["m"])
                assert ids.shape == (4, 5) and (ids >= 0).all()
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=searcher) for _ in range(4)]
    for t in threads:
        t.start()
    extra = clustered(rng, 1_000)
    for start in range(0, 1_000, 100):  # crosses exact_max: the switch to IVF happens mid-search
        index.add("m", np.arange(1_000 + start, 1_100 + start), extra[start:start + 100])
        index.remove("m", np.arange(start // 10, start // 10 + 5))
    assert index.wait_for_retraining(60)  # the background retrain swaps in while searches run
    stop.set()
    for t in threads:
        t.join()
    assert not errors, errors
    assert index.kind("m") == "ivf" and len(index) == 2_000 - 50


def test_ivf_scans_codes_but_returns_exact_similarities_and_keeps_them_in_step(tmp_path):
    """The IVF shard scans 8-bit codes and re-ranks by exact inner product: the similarities it
    returns are the exact ones of the ids it returns; vectors added after training and removed
    ones are seen by the codes too; a snapshot restores the codes exactly."""
    rng = np.random.default_rng(8)
    vecs = clustered(rng, 4_000)
    ids = np.arange(4_000, dtype=np.int64) + 10
    index = FaissIndex(D, exact_max=1_000, nprobe=16)
    index.add("m", ids[:3_000], vecs[:3_000])
    assert index.wait_for_retraining(60) and index.kind("m") == "ivf"
    index.add("m", ids[3_000:], vecs[3_000:])  # after training: encoded into the codes as well
    q = clustered(np.random.default_rng(9), 50)
    sims, got = index.search(q, 10, map_ids=["m"])
    assert (got >= 0).all() and (np.diff(sims, axis=1) <= 1e-7).all()
    np.testing.assert_allclose(sims, np.einsum("qd,qkd->qk", q, vecs[got - 10]), atol=1e-5)
    _, want = brute_force(q, ids, vecs, 10)
    assert np.mean([len(set(g) & set(w)) / 10 for g, w in zip(got, want)]) >= 0.95
    # A vector added after training is found as its own best match, with similarity 1.
    late = clustered(np.random.default_rng(10), 3)
    index.add("m", np.array([90_001, 90_002, 90_003]), late)
    s1, i1 = index.search(late, 1, map_ids=["m"])
    np.testing.assert_array_equal(i1[:, 0], [90_001, 90_002, 90_003])
    np.testing.assert_allclose(s1[:, 0], 1.0, atol=1e-5)
    index.remove("m", np.array([90_002]))
    assert 90_002 not in index.search(late, 10, map_ids=["m"])[1]
    path = tmp_path / "ivf.snapshot"
    index.save(path)
    loaded = FaissIndex.load(path)
    for a, b in zip(index.search(q, 10, map_ids=["m"]), loaded.search(q, 10, map_ids=["m"])):
        np.testing.assert_array_equal(a, b)


def test_search_sets_faiss_threads_in_the_calling_thread():
    """OpenMP's thread count is per thread: a search in a request thread must run with the
    index's setting, not the process default (all cores)."""
    import faiss

    rng = np.random.default_rng(11)
    seen: dict[str, int] = {}

    def in_thread(name: str, index: FaissIndex) -> None:
        def run() -> None:
            index.search(unit(rng, 3), 2, map_ids=["m"])
            seen[name] = faiss.omp_get_max_threads()
        t = threading.Thread(target=run)
        t.start()
        t.join()

    before = faiss.omp_get_max_threads()
    try:
        faiss.omp_set_num_threads(1)
        captured = FaissIndex(D)  # threads=None: the constructing thread's setting
        captured.add("m", np.arange(50), unit(rng, 50))
        in_thread("captured", captured)
        lone = FaissIndex(D, threads=1, idle_threads=2)
        lone.add("m", np.arange(50), unit(rng, 50))
        in_thread("alone", lone)
    finally:
        faiss.omp_set_num_threads(before)
    assert seen == {"captured": 1, "alone": 2}


def test_writes_during_a_background_retrain_are_replayed_into_the_new_shard():
    """The switch to IVF trains off the lock: meanwhile the old shard serves exact results and
    takes adds, upserts and removes, and the new shard holds exactly the same vectors after it."""
    rng = np.random.default_rng(12)
    vecs = clustered(rng, 2_000)
    ids = np.arange(2_000, dtype=np.int64)
    index = FaissIndex(D, exact_max=1_000, nprobe=64)
    trained, swap = threading.Event(), threading.Event()

    def hold() -> None:
        trained.set()
        assert swap.wait(60)

    index._before_swap = hold
    index.add("m", ids[:1_500], vecs[:1_500])  # above exact_max: the retrain starts
    assert trained.wait(60)
    assert index.kind("m") == "exact" and index.retraining() == ["m"]
    index.add("m", ids[1_500:], vecs[1_500:])
    index.remove("m", ids[:100])
    moved = clustered(rng, 10)
    index.add("m", ids[200:210], moved)  # upsert of vectors the retrain copied
    want_vecs = vecs.copy()
    want_vecs[200:210] = moved
    q = clustered(np.random.default_rng(13), 5)
    assert_same_neighbours(index.search(q, 10, map_ids=["m"]), brute_force(q, ids[100:], want_vecs[100:], 10))
    swap.set()
    assert index.wait_for_retraining(60)
    assert index.kind("m") == "ivf" and index.retraining() == [] and index.count("m") == 1_900
    got_ids, got_vecs = index.contents("m")
    np.testing.assert_array_equal(got_ids, ids[100:])
    np.testing.assert_allclose(got_vecs, want_vecs[100:], atol=1e-6)
    sims, found = index.search(moved[:3], 1, map_ids=["m"])
    np.testing.assert_array_equal(found[:, 0], ids[200:203])
    np.testing.assert_allclose(sims[:, 0], 1.0, atol=1e-5)


def test_ivf_probes_from_the_hnsw_graph_match_the_flat_quantizer():
    """An unrestricted IVF search takes its probes from an HNSW graph over the centroids: the
    same results as probing with the exact (flat) quantizer, at the nprobe asked for per call
    (not the index's own nprobe attribute, which stays at FAISS's default of 1)."""
    import faiss

    from sgalign_server.index.shard import Shard

    rng = np.random.default_rng(12)
    vecs = clustered(rng, 6_000)
    ids = np.arange(6_000, dtype=np.int64) * 2
    shard = Shard(D)
    shard.build(ids, vecs, exact_max=1_000, nlist=None)
    assert shard.kind == "ivf" and shard._codes.nprobe == 1
    q = clustered(np.random.default_rng(13), 60)
    for nprobe in (1, 4, 16):
        sims, got = shard.search(q, 10, nprobe, None)
        _, cands = shard._codes.search(q, 40, params=faiss.SearchParametersIVF(nprobe=nprobe))
        want_sims, want = shard._rerank(q, cands, 10)
        assert np.mean(got == want) >= 0.98, nprobe  # (here all the same lists: identical results)
        found = got >= 0
        np.testing.assert_allclose(sims[found], np.einsum("qd,qd->q", q[np.nonzero(found)[0]], vecs[got[found] // 2]),
                                   atol=1e-5)
    _, wide = shard.search(q, 10, 16, None)
    _, narrow = shard.search(q, 10, 1, None)
    _, exact = brute_force(q, ids, vecs, 10)
    recall = [np.mean([len(set(g) & set(w)) / 10 for g, w in zip(r, exact)]) for r in (narrow, wide)]
    assert recall[1] >= 0.95 and recall[1] > recall[0] + 0.1, recall  # the per-call nprobe is used
