"""Uploads against a real server (SQLite in tmp_path): modality subsets, idempotency, streaming."""

from __future__ import annotations

import grpc
import numpy as np
import pytest

from sgalign_client.fragment import Fragment, Node

from map_fixtures import make_fragment, make_room, running_server, sqlite_settings


@pytest.mark.parametrize("modalities", ["P", "S", "T", "R", "PS", "TR", "PSTR", "PMSTR"])
def test_upload_every_modality_subset(server, modalities: str) -> None:
    room = make_room(0, n=12)
    fragment = make_fragment(room, range(12), key=f"k-{modalities}", modalities=modalities)
    if "M" in modalities:  # the synthetic room has no meshes: give two nodes a tetrahedron
        tet = dict(vertices=np.eye(4, 3, dtype=np.float32), faces=np.array([[0, 1, 2], [0, 1, 3], [1, 2, 3]]))
        from sgalign_client.fragment import Mesh

        nodes = tuple(n.replace(mesh=Mesh(**tet)) if i < 2 else n for i, n in enumerate(fragment.nodes))
        fragment = fragment.replace(nodes=nodes)
    reply = server.client.upload(fragment)
    assert reply.created
    assert list(reply.node_keys) == fragment.node_ids
    assert len(set(reply.node_ids)) == len(fragment.nodes)
    info, back, node_ids = server.client.get_fragment(reply.fragment.fragment_id)
    assert back == fragment  # bit-identical round trip through the store
    assert node_ids == list(reply.node_ids)
    assert info.num_edges == len(fragment.edges)
    assert info.content_hash == reply.fragment.content_hash and len(info.content_hash) == 64


def test_idempotent_reupload(server) -> None:
    room = make_room(1)
    fragment = make_fragment(room, range(20), key="scan-7")
    first = server.client.upload(fragment)
    again = server.client.upload(fragment)
    assert first.created and not again.created
    assert again.fragment.fragment_id == first.fragment.fragment_id
    assert list(again.node_ids) == list(first.node_ids)
    seq = server.server.maps.store.last_seq()
    changed = fragment.replace(nodes=fragment.nodes[:-1], edges=fragment.edges[:-1])
    with pytest.raises(grpc.RpcError) as err:
        server.client.upload(changed)
    assert err.value.code() == grpc.StatusCode.ALREADY_EXISTS
    assert "scan-7" in err.value.details()
    assert server.server.maps.store.last_seq() == seq
    assert len(server.client.list_fragments("lab")) == 1
    # the same content under another key, or without a key, is a new fragment
    assert server.client.upload(fragment, key="scan-8").created
    assert server.client.upload(fragment, key="").fragment.fragment_id != first.fragment.fragment_id


def test_upload_summary_finds_the_overlapping_fragment(server) -> None:
    room, other = make_room(2), make_room(3)
    a = server.client.upload(make_fragment(room, range(0, 20), session="r1", seed=1, prefix="a"))
    server.client.upload(make_fragment(other, range(0, 20), session="r3", seed=3, prefix="c"))
    b = server.client.upload(make_fragment(room, range(8, 28), session="r2", seed=2, prefix="b", key="b"))
    best = b.overlaps[0]
    assert best.fragment_id == a.fragment.fragment_id and best.overlaps
    assert best.mutual_matches >= 10
    assert len(b.overlaps) == 2 and b.overlaps[1].alignment_score < best.alignment_score
    assert best.HasField("registration") and best.registration.inliers >= 10
    assert best.registration.rmse < 0.05  # the rooms' frames differ by a rigid transform only
    assert 0 < b.overlap_threshold < 1
    # the summary reuses the merge's verification of the pair, oriented from the upload to the
    # stored fragment (the merge verifies each pair in one direction), and so does AlignFragments
    aligned = server.client.align(b.fragment.fragment_id, a.fragment.fragment_id)
    np.testing.assert_array_equal(best.registration.transform.matrix, aligned.registration.transform.matrix)
    # an idempotent re-upload answers with the same summary (from the pairs kept at the upload)
    again = server.client.upload(make_fragment(room, range(8, 28), session="r2", seed=2, prefix="b", key="b"))
    assert not again.created and list(again.overlaps) == list(b.overlaps)


def test_summary_answers_from_the_maps_poses_where_the_merge_had_links_enough(server) -> None:
    """Four scans of one room: the fourth upload's merge verifies one stored scan, every node
    matched (a revisit, MergeConfig.revisit_share), and the summary checks the other two under
    the transforms the map's poses give."""
    room = make_room(5)
    ups = [server.client.upload(make_fragment(room, range(20), session=f"r{k}", seed=10 + k, prefix=f"s{k}", key=f"s{k}"))
           for k in range(4)]
    last = ups[-1]
    assert len(last.overlaps) == 3 and all(o.overlaps for o in last.overlaps)
    merge = server.server.maps.merger
    posed = [o for o in last.overlaps if o.fragment_id not in {
        str(k) for k in merge.add(*server.server.maps._merge_input(int(last.fragment.fragment_id))).checked}]
    assert len(posed) == 2  # the replay's links are the one the merge made; the others: the map's
    # an idempotent re-upload answers with the same summary
    again = server.client.upload(make_fragment(room, range(20), session="r3", seed=13, prefix="s3", key="s3"))
    assert not again.created and list(again.overlaps) == list(last.overlaps)
    for o in posed:
        assert o.registration.inliers == 20 and o.registration.rmse < 0.01
        # the map's transform agrees with a registration of the pair made now (AlignFragments)
        aligned = server.client.align(last.fragment.fragment_id, o.fragment_id)
        np.testing.assert_allclose(o.registration.transform.matrix, aligned.registration.transform.matrix, atol=1e-3)


def test_summary_takes_the_merges_ranking_and_registers_nothing_itself(tmp_path, baseline_encoder) -> None:
    """Six scans of one room, tied on every score: the summary lists the pairs the merge verified
    or posed and registers none itself (the metrics count where each answer came from). The
    merge ranks the whole map: the overlap queries' index settings (one neighbour per node, one
    fragment scored) do not narrow the summary."""
    import dataclasses
    import urllib.request

    from sgalign_server.service.security import Security

    settings = dataclasses.replace(sqlite_settings(tmp_path / "d"), security=Security(metrics_port=0))
    with running_server(settings, baseline_encoder) as r:
        maps = r.server.maps
        maps.config = dataclasses.replace(maps.config, candidate_k=1, max_candidates=1)
        room = make_room(6)
        ups = [r.client.upload(make_fragment(room, range(20), session=f"r{k}", seed=20 + k, prefix=f"t{k}", key=f"t{k}"))
               for k in range(6)]
        text = urllib.request.urlopen(f"http://127.0.0.1:{r.server.security.metrics_port}/metrics", timeout=10).read()
    assert [len(u.overlaps) for u in ups] == [0, 1, 2, 3, 3, 3]
    assert all(o.overlaps and o.registration.inliers == 20 for u in ups for o in u.overlaps)
    text = text.decode()
    # uploads 2-6 list 1, 2, 3, 3, 3 stored scans: the merge's link (a revisit verifies one
    # pair), then the map's poses for the rest (0, 1, 2, 2, 2)
    assert 'sgalign_pair_registrations_total{source="merge"} 5.0' in text
    assert 'sgalign_pair_registrations_total{source="posed"} 7.0' in text
    assert 'source="registered"' not in text


def test_streamed_upload_of_a_fragment_over_the_unary_limit(tmp_path, baseline_encoder) -> None:
    limit = 256 * 1024
    rng = np.random.default_rng(0)
    big = Node(id="cloud", points=rng.random((30_000, 3), dtype=np.float32) * 2, caption="a big grey wall")
    room = make_room(4, n=5)
    fragment = make_fragment(room, range(5), key="big")
    fragment = fragment.replace(nodes=fragment.nodes + (big,))
    size = len(__import__("sgalign_client.convert", fromlist=["x"]).fragment_to_proto(fragment).SerializeToString())
    assert size > limit
    with running_server(sqlite_settings(tmp_path / "d", max_message_bytes=limit), baseline_encoder) as r:
        with pytest.raises(grpc.RpcError) as err:  # unary: refused by the message limit
            from sgalign.v1 import map_service_pb2 as pb, map_service_pb2_grpc as pb_grpc
            from sgalign_client.convert import fragment_to_proto

            with grpc.insecure_channel(r.target) as ch:
                pb_grpc.MapServiceStub(ch).UploadFragment(pb.UploadFragmentRequest(fragment=fragment_to_proto(fragment)),
                                                          timeout=20)
        assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert r.client.list_fragments() == []
        reply = r.client.upload(fragment)  # the client streams it in chunks
        assert reply.created and len(reply.node_ids) == 6
        assert r.client.upload(fragment).fragment.fragment_id == reply.fragment.fragment_id  # idempotent too
        _, back, _ = r.client.get_fragment(reply.fragment.fragment_id)  # a reply over the unary limit
        assert back == fragment


def test_concurrent_uploads_with_one_key_store_one_fragment(server) -> None:
    from concurrent.futures import ThreadPoolExecutor

    fragment = make_fragment(make_room(5), range(15), key="race")
    with ThreadPoolExecutor(4) as pool:
        replies = list(pool.map(lambda _: server.client.upload(fragment), range(4)))
    assert len({r.fragment.fragment_id for r in replies}) == 1
    assert sum(r.created for r in replies) == 1
    assert len(server.client.list_fragments()) == 1


def test_empty_fragment_is_rejected(server) -> None:
    with pytest.raises(grpc.RpcError) as err:
        server.client.upload(Fragment(nodes=(), map_id="lab", session="r"))
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.value.details().startswith("nodes")
