"""Queries, listing, deletion, the unified graph, health and reflection against a real server."""

from __future__ import annotations

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from map_fixtures import make_fragment, make_room, running_server, sqlite_settings


@pytest.fixture
def lab(server):  # noqa: ANN001, ANN201
    """Map "lab": robot1 and robot2 see overlapping halves of room 0; robot3 sees room 9.
    Map "office": one fragment of room 0 again."""
    room, other = make_room(0), make_room(9)
    up = server.client.upload
    server.ids = {
        "a": up(make_fragment(room, range(0, 18), session="robot1", seed=1, prefix="a", key="a")),
        "b": up(make_fragment(room, range(10, 30), session="robot2", seed=2, prefix="b", key="b")),
        "c": up(make_fragment(other, range(0, 20), session="robot3", seed=3, prefix="c", key="c")),
        "o": up(make_fragment(room, range(0, 30), map_id="office", session="robot1", seed=4, prefix="o")),
    }
    return server


def test_match_inline_query_finds_the_shared_objects(lab) -> None:  # noqa: ANN001
    room = make_room(0)
    query = make_fragment(room, range(12, 16), seed=7, prefix="q")  # objects 12..15: in a and b
    reply = lab.client.match(query, map_id="lab", top_k=3)
    assert [r.node_key for r in reply.nodes] == ["q0", "q1", "q2", "q3"]
    a, b = lab.ids["a"], lab.ids["b"]
    for k, row in enumerate(reply.nodes):
        assert [m.rank for m in row.matches] == [1, 2, 3]
        sims = [m.similarity for m in row.matches]
        assert sims == sorted(sims, reverse=True)
        assert all(m.map_id == "lab" for m in row.matches)
        best_two = {(m.fragment_id, m.node_key) for m in row.matches[:2]}
        assert best_two == {(a.fragment.fragment_id, f"a{12 + k}"), (b.fragment.fragment_id, f"b{2 + k}")}
        assert row.matches[0].similarity > 0.8  # the same object seen in another frame
        assert row.matches[0].node_id in (list(a.node_ids) + list(b.node_ids))
    assert len(lab.client.list_fragments()) == 4  # an inline query is never stored


def test_a_pair_is_registered_once_and_answers_the_same_both_ways(lab) -> None:  # noqa: ANN001
    """ScoreOverlap and AlignFragments reuse the registration of a stored pair: the one the merge made
    when the second fragment was uploaded, or the first one a query made; asked the other way
    round, they answer with its inverse. The merge's is the one a query would make (a pair is
    always registered from the same side), so the answers do not depend on what ran before."""
    from sgalign_server.model.lru import LRU

    a, b, c = (lab.ids[k].fragment.fragment_id for k in "abc")
    maps = lab.server.maps
    hits = maps._pairs.hits
    first = lab.client.overlap(b, map_id="lab")
    assert maps._pairs.hits > hits  # b's upload verified b against a: not registered again
    assert lab.client.overlap(b, map_id="lab") == first
    maps._pairs = LRU(16)  # forgotten (as after a restart): registered again, the same answer
    assert lab.client.overlap(b, map_id="lab") == first
    T_ab = np.array(first.results[0].registration.transform.matrix).reshape(4, 4)  # a <- b
    back = lab.client.overlap(a, map_id="lab")
    assert back.results[0].fragment_id == b and back.results[0].overlaps
    T_ba = np.array(back.results[0].registration.transform.matrix).reshape(4, 4)
    np.testing.assert_allclose(T_ba @ T_ab, np.eye(4), atol=1e-12)
    assert back.results[0].registration.inliers == first.results[0].registration.inliers
    aligned, reverse = lab.client.align(b, a), lab.client.align(a, b)
    np.testing.assert_allclose(np.array(aligned.registration.transform.matrix).reshape(4, 4), T_ab, atol=1e-12)
    np.testing.assert_allclose(np.array(reverse.registration.transform.matrix).reshape(4, 4), T_ba, atol=1e-12)
    assert aligned.overlaps and reverse.overlaps
    far, again = lab.client.align(b, c), lab.client.align(b, c)  # registered by the first call, kept
    assert far == again and not far.overlaps


def test_the_merge_child_hands_its_registrations_to_the_overlap_question(tmp_path, baseline_encoder) -> None:  # noqa: ANN001
    from sgalign_server.model.lru import LRU

    room = make_room(0)
    with running_server(sqlite_settings(tmp_path / "data", merge_process=1), baseline_encoder) as r:
        a = r.client.upload(make_fragment(room, range(0, 18), session="robot1", seed=1, prefix="a", key="a"))
        b = r.client.upload(make_fragment(room, range(10, 30), session="robot2", seed=2, prefix="b", key="b"))
        maps = r.server.maps
        hits = maps._pairs.hits
        first = r.client.overlap(b.fragment.fragment_id, map_id="lab")
        assert first.results[0].fragment_id == a.fragment.fragment_id and first.results[0].overlaps
        assert maps._pairs.hits == hits + 1
        maps._pairs = LRU(16)
        assert r.client.overlap(b.fragment.fragment_id, map_id="lab") == first


def test_with_the_overlay_check_on_every_overlap_query_verifies_afresh(tmp_path, baseline_encoder) -> None:  # noqa: ANN001
    """Kept registrations answer only the default verdict (the evidence rule): a server whose
    overlap question also runs the overlay check verifies each query itself."""
    from sgalign_server.index.faiss_index import FaissIndex
    from sgalign_server.map_values import MapsConfig, Scope
    from sgalign_server.maps import Maps
    from sgalign_server.matching.verify import VerifyConfig
    from sgalign_server.store.repository import Store

    store = Store.open(Store.sqlite_url(tmp_path))
    index = FaissIndex.open(store, tmp_path / "index.faiss", baseline_encoder.dim, baseline_encoder.version)
    maps = Maps(store, index, baseline_encoder, MapsConfig(verify=VerifyConfig(max_conflict_share=0.4)))
    try:
        room = make_room(0)
        a = maps.upload(make_fragment(room, range(0, 18), session="robot1", seed=1, prefix="a"))
        b = maps.upload(make_fragment(room, range(10, 30), session="robot2", seed=2, prefix="b"))
        hits = maps._pairs.hits
        result = maps.score_overlap(str(b.fragment.fragment_id), Scope(map_id="lab"))[0]
        assert maps._pairs.hits == hits  # not answered from the merge's registration
        fresh = maps._verify(maps._load(b.fragment.fragment_id).fragment, maps._load(b.fragment.fragment_id).vectors,
                             maps._load(a.fragment.fragment_id))
        assert result.fragment.fragment_id == a.fragment.fragment_id and result.overlaps == fresh.overlaps
        np.testing.assert_array_equal(result.registration.T, fresh.registration.T)
    finally:
        maps.close_records()
        store.close()


def test_match_scopes(lab) -> None:  # noqa: ANN001
    a, b, c = (lab.ids[k].fragment.fragment_id for k in "abc")
    only_r2 = lab.client.match(a, map_id="lab", sessions=["robot2"], top_k=5)
    assert {m.session for r in only_r2.nodes for m in r.matches} == {"robot2"}
    only_c = lab.client.match(a, fragment_ids=[c], top_k=2)
    assert {m.fragment_id for r in only_c.nodes for m in r.matches} == {c}
    everything = lab.client.match(a, top_k=50)
    maps = {m.map_id for r in everything.nodes for m in r.matches}
    assert maps == {"lab", "office"}
    assert a not in {m.fragment_id for r in everything.nodes for m in r.matches}  # its own nodes left out
    strict = lab.client.match(a, map_id="lab", top_k=50, min_similarity=0.9)
    assert all(m.similarity >= 0.9 for r in strict.nodes for m in r.matches)
    assert 0 < sum(len(r.matches) for r in strict.nodes) < sum(len(r.matches) for r in everything.nodes)
    assert lab.client.match(a, map_id="lab", fragment_ids=[lab.ids["o"].fragment.fragment_id]).nodes[0].matches == []


def test_score_overlap_and_align(lab) -> None:  # noqa: ANN001
    a, b, c = (lab.ids[k].fragment.fragment_id for k in "abc")
    reply = lab.client.overlap(b, map_id="lab")
    assert reply.results[0].fragment_id == a
    best = reply.results[0]
    assert best.overlaps and best.alignment_score >= reply.overlap_threshold
    assert best.mutual_matches >= 8
    T = np.array(best.registration.transform.matrix).reshape(4, 4)
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    assert best.registration.rmse < 0.05 and best.registration.inliers >= 8
    assert b not in [r.fragment_id for r in reply.results]
    # the transform maps b's coordinates onto a's: check it on a shared object's box centre
    _, frag_a, _ = lab.client.get_fragment(a)
    _, frag_b, _ = lab.client.get_fragment(b)
    pa, pb = frag_a.node("a12").box.center, frag_b.node("b2").box.center
    np.testing.assert_allclose(T[:3, :3] @ pb + T[:3, 3], pa, atol=1e-3)

    aligned = lab.client.align(b, a)
    assert aligned.overlaps and aligned.alignment_score == pytest.approx(best.alignment_score)
    pairs = {(m.source_node_key, m.reference_node_key) for m in aligned.matches}
    assert {(f"b{k}", f"a{10 + k}") for k in range(8)} <= pairs
    np.testing.assert_allclose(aligned.registration.transform.matrix, best.registration.transform.matrix)
    far = lab.client.align(b, c)
    assert far.alignment_score < aligned.alignment_score


def test_align_returns_the_transform_of_a_pair_below_the_verdicts_score_gate(tmp_path, baseline_encoder) -> None:  # noqa: ANN001
    """A service whose verdict needs an alignment score of 0.95: the two halves of a room do not
    overlap by it, and no registration is made for the overlap question, yet AlignFragments
    still registers them when asked, and the transform puts the shared objects where they are."""
    from sgalign_server.index.faiss_index import FaissIndex
    from sgalign_server.map_values import MapsConfig, Scope
    from sgalign_server.maps import Maps
    from sgalign_server.matching.verify import VerifyConfig
    from sgalign_server.store.repository import Store

    store = Store.open(Store.sqlite_url(tmp_path))
    index = FaissIndex.open(store, tmp_path / "index.faiss", baseline_encoder.dim, baseline_encoder.version)
    maps = Maps(store, index, baseline_encoder, MapsConfig(verify=VerifyConfig(min_alignment_score=0.95)))
    try:
        room = make_room(0)
        a = maps.upload(make_fragment(room, range(0, 18), session="robot1", seed=1, prefix="a")).fragment
        b = maps.upload(make_fragment(room, range(10, 30), session="robot2", seed=2, prefix="b")).fragment
        answer = maps.score_overlap(str(b.fragment_id), Scope(map_id="lab"))[0]
        assert not answer.overlaps and answer.registration is None  # below the gate: not registered
        aligned = maps.align(str(b.fragment_id), str(a.fragment_id))
        assert aligned.alignment_score < 0.95 and not aligned.overlaps
        T = np.asarray(aligned.registration.T)
        frag_a, frag_b = maps._load(a.fragment_id).fragment, maps._load(b.fragment_id).fragment
        for k in range(8):  # b0..b7 are a10..a17
            pa, pb = frag_a.node(f"a{10 + k}").box.center, frag_b.node(f"b{k}").box.center
            np.testing.assert_allclose(T[:3, :3] @ pb + T[:3, 3], pa, atol=1e-3)
        # registered once: asked again, or the other way round, the same transform (turned), kept
        registered = maps._ungated.misses
        np.testing.assert_array_equal(np.asarray(maps.align(str(b.fragment_id), str(a.fragment_id)).registration.T), T)
        back = np.asarray(maps.align(str(a.fragment_id), str(b.fragment_id)).registration.T)
        np.testing.assert_allclose(back @ T, np.eye(4), atol=1e-9)
        assert maps._ungated.misses == registered and maps._ungated.hits >= 2
    finally:
        maps.close_records()
        store.close()


def test_list_get_and_delete(lab) -> None:  # noqa: ANN001
    c = lab.client
    assert [(m.map_id, m.num_sessions, m.num_fragments, m.num_nodes) for m in c.list_maps()] == [
        ("lab", 3, 3, 58), ("office", 1, 1, 30)]
    assert [(s.session, s.num_fragments) for s in c.list_sessions("lab")] == [
        ("robot1", 1), ("robot2", 1), ("robot3", 1)]
    assert [f.key for f in c.list_fragments("lab")] == ["a", "b", "c"]
    assert [f.key for f in c.list_fragments("lab", "robot2")] == ["b"]
    a = lab.ids["a"].fragment.fragment_id
    deleted = c.delete_fragment(a)
    assert deleted.fragment_id == a and deleted.seq > 0
    with pytest.raises(grpc.RpcError) as err:
        c.get_fragment(a)
    assert err.value.code() == grpc.StatusCode.NOT_FOUND
    gone = set(lab.ids["a"].node_ids)
    hits = c.match(lab.ids["b"].fragment.fragment_id, top_k=50)
    assert not gone & {m.node_id for r in hits.nodes for m in r.matches}  # the index forgot them
    assert c.delete_session("lab", "robot3") == [lab.ids["c"].fragment.fragment_id]
    assert [f.key for f in c.list_fragments("lab")] == ["b"]
    assert [s.session for s in c.list_sessions("lab")] == ["robot2"]
    assert c.upload(make_fragment(make_room(0), range(0, 18), session="robot1", seed=1, prefix="a", key="a")).created


def test_unified_graph_pages(lab) -> None:  # noqa: ANN001
    pages = list(lab.client.unified_graph_pages("lab", page_size=7))
    assert [p.page for p in pages] == list(range(len(pages))) and pages[-1].last
    assert not any(p.last for p in pages[:-1])
    assert all(len(p.nodes) == 7 for p in pages[:-1]) and len(pages) == 8  # 50 fused nodes
    graph = lab.client.unified_graph("lab")
    # 58 stored nodes; a and b share objects 10..17 (merged), and their 7 edges between them coincide
    assert graph.merged and len(graph.nodes) == 50 == pages[0].total_nodes
    assert len(graph.edges) == 17 + 19 + 19 - 7
    cluster_ids = [n.cluster_id for n in graph.nodes]
    assert len(set(cluster_ids)) == 50
    assert all(n.cluster_id == min(m.node_id for m in n.members) for n in graph.nodes)
    assert sorted(len(n.members) for n in graph.nodes).count(2) == 8
    assert {e.source for e in graph.edges} | {e.target for e in graph.edges} <= set(cluster_ids)
    seen: set[int] = set()
    for p in pages:  # an edge comes once both of its ends have been sent
        seen |= {n.cluster_id for n in p.nodes}
        assert all(e.source in seen and e.target in seen for e in p.edges)
    assert graph.nodes[0].label and graph.nodes[0].HasField("box")
    assert all(e.relations == ["next to"] for e in graph.edges)


def test_health_and_reflection(server) -> None:  # noqa: ANN001
    with grpc.insecure_channel(server.target) as ch:
        health = health_pb2_grpc.HealthStub(ch)
        for name in ("", "sgalign.v1.MapService"):
            status = health.Check(health_pb2.HealthCheckRequest(service=name), timeout=5).status
            assert status == health_pb2.HealthCheckResponse.SERVING
        refl = reflection_pb2_grpc.ServerReflectionStub(ch)
        replies = list(refl.ServerReflectionInfo(iter([
            reflection_pb2.ServerReflectionRequest(list_services=""),
            reflection_pb2.ServerReflectionRequest(file_containing_symbol="sgalign.v1.MapService"),
        ]), timeout=5))
        services = {s.name for s in replies[0].list_services_response.service}
        assert {"sgalign.v1.MapService", "grpc.health.v1.Health"} <= services
        assert replies[1].file_descriptor_response.file_descriptor_proto
    server.server.stop(grace=0)
    status = server.server.health._server_status  # drained: NOT_SERVING from the first moment of stop
    assert all(v == health_pb2.HealthCheckResponse.NOT_SERVING for v in status.values())


def test_concurrent_searches_and_uploads(lab) -> None:  # noqa: ANN001
    from concurrent.futures import ThreadPoolExecutor

    room = make_room(0)
    b = lab.ids["b"].fragment.fragment_id

    def read(i: int) -> int:
        if i % 2:
            return len(lab.client.match(b, map_id="lab", top_k=3).nodes)
        return len(lab.client.overlap(b, map_id="lab").results)

    def write(i: int) -> int:
        return len(lab.client.upload(make_fragment(room, range(i, i + 10), session=f"w{i}", seed=20 + i,
                                                   key=f"w{i}")).node_ids)

    with ThreadPoolExecutor(8) as pool:
        reads = [pool.submit(read, i) for i in range(24)]
        writes = [pool.submit(write, i) for i in range(6)]
        assert [f.result() for f in writes] == [10] * 6
        assert all(f.result() > 0 for f in reads)
    assert len(lab.client.list_fragments("lab")) == 3 + 6
    index, store = lab.server.maps.index, lab.server.maps.store
    assert index.applied_seq == store.last_seq()
    assert len(index) == sum(m.num_nodes for m in store.list_maps())
