"""Inputs at the service edge: cancelled and timed-out streams, non-finite floats, empty
inline queries, oversized stream headers; each against a real server."""

from __future__ import annotations

import json
import logging
import threading
import time

import grpc
import pytest

from sgalign.v1 import fragment_pb2 as fpb, map_service_pb2 as pb, map_service_pb2_grpc as pb_grpc
from sgalign_client.convert import fragment_to_proto

from map_fixtures import make_fragment, make_room

INVALID, EXHAUSTED = grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.RESOURCE_EXHAUSTED


@pytest.fixture
def stub(server):  # noqa: ANN001, ANN201
    with grpc.insecure_channel(server.target) as channel:
        yield pb_grpc.MapServiceStub(channel)


def _stream_lines(caplog) -> list[logging.LogRecord]:  # noqa: ANN001
    """The JSON request lines of UploadFragmentStream calls."""
    return [r for r in caplog.records if r.name == "sgalign_server.requests"
            and r.getMessage().startswith("{") and "UploadFragmentStream" in r.getMessage()]


def _abandon_a_stream(stub, caplog, how: str) -> str:  # noqa: ANN001
    """Send a header and some data, then cancel or let the deadline pass; the status logged."""
    release, seen = threading.Event(), len(_stream_lines(caplog))

    def chunks():  # noqa: ANN202
        yield pb.UploadFragmentChunk(header=pb.UploadHeader(total_bytes=1000))
        yield pb.UploadFragmentChunk(data=b"\0" * 10)
        release.wait(10)

    try:
        future = stub.UploadFragmentStream.future(chunks(), timeout=0.3 if how == "deadline" else 20)
        if how == "cancel":
            time.sleep(0.2)
            future.cancel()
        deadline = time.monotonic() + 10
        while len(_stream_lines(caplog)) == seen and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        release.set()
    lines = _stream_lines(caplog)[seen:]
    assert len(lines) == 1 and lines[0].levelno == logging.INFO and lines[0].exc_info is None
    return json.loads(lines[0].getMessage())["status"]


@pytest.mark.parametrize("how, code", [("cancel", "CANCELLED"), ("deadline", "DEADLINE_EXCEEDED")])
def test_an_abandoned_upload_stream_is_logged_as_such_not_internal(server, stub, caplog, how, code) -> None:  # noqa: ANN001
    """gRPC may deliver the end of the stream before the cancellation (the servicer then finds the data
    short: INVALID_ARGUMENT), and a client's deadline may reach the server as its cancel; never INTERNAL."""
    caplog.set_level(logging.INFO)
    statuses = [_abandon_a_stream(stub, caplog, how) for _ in range(8)]
    assert set(statuses) <= {code, "CANCELLED", "INVALID_ARGUMENT"} and code in statuses, statuses
    time.sleep(0.2)  # whatever the server logs after the calls' lines
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR], [r.getMessage() for r in caplog.records]
    assert "INTERNAL" not in caplog.text and "Traceback" not in caplog.text
    server.client.upload(make_fragment(make_room(0, n=4), range(4)))  # still serving
    assert server.client.list_fragments()


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_a_non_finite_min_similarity_is_invalid(server, stub, value) -> None:  # noqa: ANN001
    stored = server.client.upload(make_fragment(make_room(0, n=5), range(5))).fragment.fragment_id
    calls = [
        lambda: stub.MatchNodes(pb.MatchNodesRequest(query=pb.FragmentQuery(fragment_id=stored),
                                                     min_similarity=value), timeout=10),
        lambda: stub.AlignFragments(pb.AlignFragmentsRequest(source_fragment_id=stored, reference_fragment_id=stored,
                                                             min_similarity=value), timeout=10),
    ]
    for call in calls:
        with pytest.raises(grpc.RpcError) as err:
            call()
        assert err.value.code() == INVALID and err.value.details() == "min_similarity: must be finite"
    assert stub.MatchNodes(pb.MatchNodesRequest(query=pb.FragmentQuery(fragment_id=stored), min_similarity=0.5),
                           timeout=10).nodes


def test_an_empty_inline_query_is_invalid_like_an_empty_upload(server, stub) -> None:  # noqa: ANN001
    server.client.upload(make_fragment(make_room(0, n=5), range(5)))
    empty = fpb.Fragment(map_id="lab", session="robot1")
    with pytest.raises(grpc.RpcError) as upload:
        stub.UploadFragment(pb.UploadFragmentRequest(fragment=empty), timeout=10)
    assert upload.value.code() == INVALID and upload.value.details().startswith("nodes: ")
    query = pb.FragmentQuery(fragment=empty)
    for call in (lambda: stub.MatchNodes(pb.MatchNodesRequest(query=query), timeout=10),
                 lambda: stub.ScoreOverlap(pb.ScoreOverlapRequest(query=query), timeout=10)):
        with pytest.raises(grpc.RpcError) as err:
            call()
        assert err.value.code() == INVALID
        assert err.value.details() == "query.fragment." + upload.value.details()


def test_an_oversized_stream_header_string_is_resource_exhausted(server, stub) -> None:  # noqa: ANN001
    limit = server.settings.request_limits.max_string
    data = fragment_to_proto(make_fragment(make_room(0, n=3), range(3))).SerializeToString()
    for name in ("map_id", "session", "key"):
        header = pb.UploadHeader(total_bytes=len(data), **{name: "x" * (limit + 1)})
        with pytest.raises(grpc.RpcError) as err:
            stub.UploadFragmentStream(iter([pb.UploadFragmentChunk(header=header), pb.UploadFragmentChunk(data=data)]),
                                      timeout=10)
        assert err.value.code() == EXHAUSTED, err.value.details()
        assert err.value.details().startswith(f"header.{name}: {limit + 1} exceeds the limit of {limit}")
    assert not server.client.list_fragments()
    header = pb.UploadHeader(total_bytes=len(data), key="k")
    reply = stub.UploadFragmentStream(iter([pb.UploadFragmentChunk(header=header), pb.UploadFragmentChunk(data=data)]),
                                      timeout=20)
    assert reply.created and reply.fragment.key == "k"
    with pytest.raises(grpc.RpcError) as err:  # an empty stream still reaches the servicer
        stub.UploadFragmentStream(iter([]), timeout=10)
    assert err.value.code() == INVALID and err.value.details().startswith("chunks")
