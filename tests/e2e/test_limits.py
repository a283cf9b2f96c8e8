"""Every configurable limit, set by the real `serve` flags and environment variables, against a
real server: exceeding one answers RESOURCE_EXHAUSTED naming the field, and nothing is stored."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Iterator

import grpc
import numpy as np
import pytest

from sgalign.v1 import map_service_pb2 as pb, map_service_pb2_grpc as pb_grpc
from sgalign_client.convert import fragment_to_proto
from sgalign_client.fragment import Box, Edge, Fragment, Mesh, Node

FLAGS = ["--max-nodes", "6", "--max-edges", "10", "--max-points", "20", "--max-vertices", "8", "--max-faces", "6",
         "--max-string", "40", "--max-referrals", "2", "--max-attributes", "3", "--max-top-k", "3",
         "--max-results", "2", "--max-page-size", "5", "--max-scope-items", "2", "--max-message-bytes", "65536"]


def _serve_args(argv: list[str]) -> argparse.Namespace:
    from sgalign_server.cli import build_parser

    return build_parser().parse_args(["serve", *argv])


def _settings(data_dir: Path, argv: list[str], environ: dict[str, str]):  # noqa: ANN202
    from sgalign_server.service.settings import Settings

    return Settings.from_args(_serve_args(["--data-dir", str(data_dir), "--port", "0", "--model", "baseline", *argv]),
                              environ)


def test_flags_and_environment_set_every_limit(tmp_path: Path) -> None:
    s = _settings(tmp_path, FLAGS, {"SGALIGN_MAX_POINTS": "99", "SGALIGN_MAX_STREAM_BYTES": "100000",
                                    "SGALIGN_MAX_RESULTS": "7"})
    assert (s.limits.max_nodes, s.limits.max_edges, s.limits.max_points, s.limits.max_vertices) == (6, 10, 20, 8)
    assert (s.limits.max_faces, s.limits.max_string, s.limits.max_referrals, s.limits.max_attributes) == (6, 40, 2, 3)
    r = s.request_limits
    assert (r.max_top_k, r.max_results, r.max_page_size, r.max_scope_items, r.max_string) == (3, 2, 5, 2, 40)
    assert s.max_message_bytes == 65536 and s.max_stream_bytes == 100000  # flag beats env; env fills the rest
    env_only = _settings(tmp_path, [], {"SGALIGN_MAX_NODES": "11", "SGALIGN_MAX_TOP_K": "9"})
    assert env_only.limits.max_nodes == 11 and env_only.request_limits.max_top_k == 9
    for bad, env in ((["--max-top-k", "0"], {}), ([], {"SGALIGN_MAX_FACES": "many"})):
        with pytest.raises(ValueError, match="--max-top-k|--max-faces"):
            _settings(tmp_path, bad, env)


@pytest.fixture(scope="module")
def limited(tmp_path_factory, baseline_encoder) -> Iterator[tuple[pb_grpc.MapServiceStub, object]]:  # noqa: ANN001
    from sgalign_server.service.app import create_server

    settings = _settings(tmp_path_factory.mktemp("limits") / "data", FLAGS, {"SGALIGN_MAX_STREAM_BYTES": "100000"})
    server, port = create_server(settings, encoder=baseline_encoder)
    server.start()
    channel = grpc.insecure_channel(f"127.0.0.1:{port}", options=[("grpc.max_send_message_length", 8 << 20)])
    stub = pb_grpc.MapServiceStub(channel)
    ok = stub.UploadFragment(pb.UploadFragmentRequest(fragment=fragment_to_proto(_fragment())), timeout=30)
    assert ok.created
    try:
        yield stub, server, ok.fragment.fragment_id
    finally:
        channel.close()
        server.stop(grace=1)


def _node(i: int, **kw) -> Node:
    rng = np.random.default_rng(i)
    base = dict(id=f"n{i}", points=rng.random((10, 3)).astype(np.float32), caption=f"a chair {i}",
                box=Box(center=np.array([i, 0.0, 0.5]), size=np.ones(3)), referrals=("near the door",))
    return Node(**{**base, **kw})


def _fragment(n: int = 4, nodes: tuple[Node, ...] | None = None, edges: tuple[Edge, ...] | None = None,
              **kw) -> Fragment:
    nodes = nodes or tuple(_node(i) for i in range(n))
    edges = edges if edges is not None else tuple(Edge(nodes[i].id, nodes[i + 1].id, "near") for i in range(len(nodes) - 1))
    return Fragment(nodes=nodes, edges=edges, **{"map_id": "lab", "session": "r1", **kw})


def _with(node: Node) -> Fragment:
    return _fragment(nodes=(node, _node(1), _node(2)))


TET = np.eye(4, 3, dtype=np.float32)
UPLOADS = {
    "nodes": _fragment(7),
    "edges": _fragment(4, edges=tuple(Edge("n0", "n1", f"rel{k}") for k in range(11))),
    "point_cloud": _with(_node(0, points=np.zeros((21, 3), np.float32))),
    "mesh.vertices": _with(_node(0, mesh=Mesh(np.zeros((9, 3), np.float32), np.array([[0, 1, 2]], np.int32)))),
    "mesh.faces": _with(_node(0, mesh=Mesh(TET, np.array([[0, 1, 2]] * 7, np.int32)))),
    "caption": _with(_node(0, caption="x" * 41)),
    "referrals": _with(_node(0, referrals=("a", "b", "c"))),
    "attributes": _with(_node(0, attributes={"a": "1", "b": "2", "c": "3", "d": "4"})),
    "map_id": _fragment(map_id="m" * 41),
}


@pytest.mark.parametrize("field", sorted(UPLOADS))
def test_upload_over_a_limit_is_refused_and_stores_nothing(limited, field: str) -> None:  # noqa: ANN001
    stub, server, _ = limited
    store = server.maps.store
    seq, count = store.last_seq(), len(store.list_fragments())
    for via in ("unary", "stream"):
        msg = fragment_to_proto(UPLOADS[field])
        with pytest.raises(grpc.RpcError) as err:
            if via == "unary":
                stub.UploadFragment(pb.UploadFragmentRequest(fragment=msg), timeout=30)
            else:
                data = msg.SerializeToString()
                stub.UploadFragmentStream(iter([pb.UploadFragmentChunk(header=pb.UploadHeader(total_bytes=len(data))),
                                                pb.UploadFragmentChunk(data=data)]), timeout=30)
        assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, (via, err.value.details())
        assert field in err.value.details().split(":")[0], (via, err.value.details())
    assert (store.last_seq(), len(store.list_fragments())) == (seq, count)


def test_message_and_stream_size_limits(limited) -> None:  # noqa: ANN001
    stub, server, _ = limited
    seq = server.maps.store.last_seq()
    padded = pb.UploadFragmentRequest(fragment=fragment_to_proto(_fragment()))
    padded.fragment.frame = "f" * 70_000  # over the 64 KiB unary limit before any field check
    with pytest.raises(grpc.RpcError) as err:
        stub.UploadFragment(padded, timeout=30)
    assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    with pytest.raises(grpc.RpcError) as err:
        stub.UploadFragmentStream(iter([pb.UploadFragmentChunk(header=pb.UploadHeader(total_bytes=100_001))]),
                                  timeout=30)
    assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and err.value.details().startswith("header.total_bytes")
    assert server.maps.store.last_seq() == seq


def test_request_limits(limited) -> None:  # noqa: ANN001
    stub, server, fid = limited
    query = pb.FragmentQuery(fragment_id=fid)
    cases = {
        "top_k": lambda: stub.MatchNodes(pb.MatchNodesRequest(query=query, top_k=4), timeout=30),
        "max_results": lambda: stub.ScoreOverlap(pb.ScoreOverlapRequest(query=query, max_results=3), timeout=30),
        "page_size": lambda: list(stub.GetUnifiedGraph(pb.GetUnifiedGraphRequest(map_id="lab", page_size=6),
                                                       timeout=30)),
        "scope.sessions": lambda: stub.MatchNodes(pb.MatchNodesRequest(
            query=query, scope=pb.Scope(map_id="lab", sessions=["a", "b", "c"])), timeout=30),
        "scope.fragment_ids": lambda: stub.ScoreOverlap(pb.ScoreOverlapRequest(
            query=query, scope=pb.Scope(fragment_ids=["1", "2", "3"])), timeout=30),
        "map_id": lambda: stub.ListSessions(pb.ListSessionsRequest(map_id="m" * 41), timeout=30),
        "query.fragment.nodes": lambda: stub.MatchNodes(pb.MatchNodesRequest(
            query=pb.FragmentQuery(fragment=fragment_to_proto(UPLOADS["nodes"]))), timeout=30),
    }
    for field, call in cases.items():
        with pytest.raises(grpc.RpcError) as err:
            call()
        assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, (field, err.value.details())
        assert err.value.details().split(":")[0] == field, err.value.details()
    # at the limits themselves everything is served
    assert len(stub.MatchNodes(pb.MatchNodesRequest(query=query, top_k=3), timeout=30).nodes) == 4
    assert list(stub.GetUnifiedGraph(pb.GetUnifiedGraphRequest(map_id="lab", page_size=5), timeout=30))
