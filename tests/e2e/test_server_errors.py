"""Bad input of every kind gets the documented status code, names the field, and stores nothing."""

from __future__ import annotations

import sqlite3
import struct

import grpc
import pytest

from sgalign.v1 import fragment_pb2 as fpb, map_service_pb2 as pb, map_service_pb2_grpc as pb_grpc
from sgalign_client.convert import fragment_to_proto
from sgalign_client.fragment import Limits

from map_fixtures import make_fragment, make_room, running_server, sqlite_settings

INVALID, NOT_FOUND, EXHAUSTED = (grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.NOT_FOUND,
                                 grpc.StatusCode.RESOURCE_EXHAUSTED)


@pytest.fixture
def limited(tmp_path, baseline_encoder):  # noqa: ANN001, ANN201
    settings = sqlite_settings(tmp_path / "d", limits=Limits(max_nodes=40), max_stream_bytes=1_000_000)
    with running_server(settings, baseline_encoder) as r:
        r.client.upload(make_fragment(make_room(0, n=10), range(10), key="seed"))
        with grpc.insecure_channel(r.target) as channel:
            r.stub = pb_grpc.MapServiceStub(channel)
            yield r


def _good() -> fpb.Fragment:
    return fragment_to_proto(make_fragment(make_room(1, n=6), range(6), key="k", prefix="chair_"))


def _nan(msg: fpb.Fragment) -> None:
    msg.nodes[1].point_cloud.xyz = struct.pack("<3f", float("nan"), 0, 0) + msg.nodes[1].point_cloud.xyz[12:]


def _short(msg: fpb.Fragment) -> None:
    msg.nodes[3].point_cloud.num_points = 1
    msg.nodes[3].point_cloud.xyz = b"\0" * 10
    msg.nodes[3].point_cloud.rgb = b""


def _edge(msg: fpb.Fragment) -> None:
    msg.edges.add(source="chair_0", target="ghost", relation="next to")


def _empty_id(msg: fpb.Fragment) -> None:
    msg.nodes[2].id = ""


def _too_many(msg: fpb.Fragment) -> None:
    for i in range(41):
        msg.nodes.add(id=f"extra{i}", caption="a thing")


def _no_map(msg: fpb.Fragment) -> None:
    msg.map_id = ""


def _bad_box(msg: fpb.Fragment) -> None:
    del msg.nodes[0].box.size[:]


def _inf_box(msg: fpb.Fragment) -> None:
    msg.nodes[4].box.center[0] = float("inf")


def _dup(msg: fpb.Fragment) -> None:
    msg.nodes[1].id = "chair_0"


def _long_caption(msg: fpb.Fragment) -> None:
    msg.nodes[0].caption = "x" * 5000


CASES = [
    (_nan, INVALID, 'nodes["chair_1"].point_cloud'),
    (_short, INVALID, 'nodes["chair_3"].point_cloud.xyz: has 10 bytes, expected 12 for 1 rows'),
    (_edge, INVALID, "edges[5].target"),
    (_empty_id, INVALID, "nodes[2].id"),
    (_too_many, EXHAUSTED, "nodes"),
    (_no_map, INVALID, "map_id"),
    (_bad_box, INVALID, 'nodes["chair_0"].box'),
    (_inf_box, INVALID, 'nodes["chair_4"].box.center'),
    (_dup, INVALID, 'nodes["chair_0"].id'),
    (_long_caption, EXHAUSTED, 'nodes["chair_0"].caption'),
]


@pytest.mark.parametrize("breaker, code, field", CASES, ids=[c[0].__name__.strip("_") for c in CASES])
def test_bad_fragment_is_rejected_and_nothing_is_stored(limited, breaker, code, field) -> None:  # noqa: ANN001
    store = limited.server.maps.store
    before = (store.last_seq(), len(store.list_fragments()))
    msg = _good()
    breaker(msg)
    for send in (
        lambda: limited.stub.UploadFragment(pb.UploadFragmentRequest(fragment=msg), timeout=10),
        lambda: limited.stub.UploadFragmentStream(iter(_chunks(msg)), timeout=10),
        lambda: limited.stub.MatchNodes(pb.MatchNodesRequest(query=pb.FragmentQuery(fragment=msg)), timeout=10),
    )[: 2 if breaker is _no_map else 3]:  # a query needs no map
        with pytest.raises(grpc.RpcError) as err:
            send()
        assert err.value.code() == code, err.value.details()
        details = err.value.details().removeprefix("query.fragment.")
        assert details.startswith(field), details
        assert "Traceback" not in err.value.details()
    assert (store.last_seq(), len(store.list_fragments())) == before


def _chunks(msg: fpb.Fragment, size: int = 1000) -> list[pb.UploadFragmentChunk]:
    data = msg.SerializeToString()
    return [pb.UploadFragmentChunk(header=pb.UploadHeader(total_bytes=len(data)))] + [
        pb.UploadFragmentChunk(data=data[i:i + size]) for i in range(0, len(data), size)]


def test_malformed_streams(limited) -> None:  # noqa: ANN001
    data = _good().SerializeToString()
    header = pb.UploadFragmentChunk(header=pb.UploadHeader(total_bytes=len(data)))
    cases = [
        ([], INVALID, "chunks"),
        ([pb.UploadFragmentChunk(data=data)], INVALID, "chunks[0]"),
        ([header, pb.UploadFragmentChunk(data=data[:-1])], INVALID, "header.total_bytes"),
        ([header, pb.UploadFragmentChunk(data=data + b"x")], INVALID, "chunks[1]"),
        ([header, header], INVALID, "chunks[1]"),
        ([pb.UploadFragmentChunk(header=pb.UploadHeader(total_bytes=10**9))], EXHAUSTED, "header.total_bytes"),
        ([pb.UploadFragmentChunk(header=pb.UploadHeader(total_bytes=5)), pb.UploadFragmentChunk(data=b"\xff" * 5)],
         INVALID, "data"),
        ([pb.UploadFragmentChunk(header=pb.UploadHeader(total_bytes=len(data), sha256="00" * 32)),
          pb.UploadFragmentChunk(data=data)], INVALID, "header.sha256"),
        ([pb.UploadFragmentChunk(header=pb.UploadHeader(total_bytes=len(data), map_id="other")),
          pb.UploadFragmentChunk(data=data)], INVALID, "header.map_id"),
    ]
    for chunks, code, field in cases:
        with pytest.raises(grpc.RpcError) as err:
            limited.stub.UploadFragmentStream(iter(chunks), timeout=10)
        assert err.value.code() == code, (field, err.value.details())
        assert err.value.details().startswith(field), err.value.details()
    assert len(limited.client.list_fragments()) == 1


def test_unknown_ids_and_bad_queries(limited) -> None:  # noqa: ANN001
    c = limited.client
    stored = c.list_fragments()[0].fragment_id
    expect = [
        (lambda: c.get_fragment("999"), NOT_FOUND, "fragment_id"),
        (lambda: c.get_fragment("not-an-id"), NOT_FOUND, "fragment_id"),
        (lambda: c.get_fragment(""), INVALID, "fragment_id"),
        (lambda: c.delete_fragment("999"), NOT_FOUND, "fragment_id"),
        (lambda: c.delete_session("lab", "nobody"), NOT_FOUND, "session"),
        (lambda: c.match("999", map_id="lab"), NOT_FOUND, "query.fragment_id"),
        (lambda: c.match(stored, sessions=["robot1"]), INVALID, "scope.sessions"),
        (lambda: c.match(stored, fragment_ids=["12345"]), NOT_FOUND, "scope.fragment_ids[0]"),
        (lambda: c.match(stored, top_k=100_000), EXHAUSTED, "top_k"),
        (lambda: c.overlap("999"), NOT_FOUND, "query.fragment_id"),
        (lambda: c.align(stored, "999"), NOT_FOUND, "reference_fragment_id"),
        (lambda: c.unified_graph("nowhere"), NOT_FOUND, "map"),
        (lambda: c.unified_graph(""), INVALID, "map_id"),
        (lambda: c.list_sessions(""), INVALID, "map_id"),
        (lambda: c.list_fragments("", "robot1"), INVALID, "session"),
    ]
    for call, code, field in expect:
        with pytest.raises(grpc.RpcError) as err:
            call()
        assert err.value.code() == code, (field, err.value.details())
        assert field in err.value.details(), err.value.details()
    with pytest.raises(grpc.RpcError) as err:
        limited.stub.MatchNodes(pb.MatchNodesRequest(), timeout=10)
    assert err.value.code() == INVALID and err.value.details().startswith("query")
    assert len(c.list_fragments()) == 1


def test_an_unexpected_failure_is_internal_with_a_request_id_and_no_traceback(tmp_path, baseline_encoder) -> None:
    settings = sqlite_settings(tmp_path / "d")
    with running_server(settings, baseline_encoder) as r:
        r.client.upload(make_fragment(make_room(0, n=5), range(5)))
        with sqlite3.connect(settings.data_dir / "sgalign.db") as db:  # a real fault under the server
            db.execute("DROP TABLE edges")
        with grpc.insecure_channel(r.target) as channel:
            call = pb_grpc.MapServiceStub(channel).GetFragment.with_call
            with pytest.raises(grpc.RpcError) as err:
                call(pb.GetFragmentRequest(fragment_id="1"), timeout=10)
        assert err.value.code() == grpc.StatusCode.INTERNAL
        request_id = dict(err.value.trailing_metadata())["x-request-id"]
        assert err.value.details() == f"internal error (request id {request_id})"
        assert r.client.list_maps()  # still serving
