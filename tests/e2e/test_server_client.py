"""The typed client: a deadline on every call, retries only where a repeat cannot change the outcome."""

from __future__ import annotations

import socket

import grpc
import pytest

from sgalign_client.client import MapClient, RetryPolicy

from map_fixtures import make_fragment, make_room


class _Recorder(grpc.UnaryUnaryClientInterceptor, grpc.StreamUnaryClientInterceptor,
                grpc.UnaryStreamClientInterceptor):
    """Records (method, timeout) of every attempt the client makes."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, float | None]] = []

    def _record(self, continuation, details, request):  # noqa: ANN001, ANN202
        self.calls.append((details.method.rsplit("/", 1)[-1], details.timeout))
        return continuation(details, request)

    intercept_unary_unary = intercept_stream_unary = intercept_unary_stream = _record


def _client(target: str, **options) -> tuple[MapClient, _Recorder]:  # noqa: ANN003
    rec = _Recorder()
    channel = grpc.intercept_channel(grpc.insecure_channel(target), rec)
    policy = RetryPolicy(attempts=3, initial_backoff_s=0.01, max_backoff_s=0.02)
    return MapClient(target, channel=channel, retry=policy, timeout=2.5, **options), rec


def _dead_target() -> str:
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        return f"127.0.0.1:{s.getsockname()[1]}"


def test_retries_only_idempotent_calls() -> None:
    client, rec = _client(_dead_target())
    fragment = make_fragment(make_room(0, n=4), range(4))
    calls = [
        ("UploadFragment", lambda: client.upload(fragment, key="k"), 3),
        ("UploadFragment", lambda: client.upload(fragment, key=""), 1),
        ("MatchNodes", lambda: client.match(fragment), 3),
        ("ScoreOverlap", lambda: client.overlap("1"), 3),
        ("ListFragments", lambda: client.list_fragments(), 3),
        ("GetFragment", lambda: client.get_fragment("1"), 3),
        ("DeleteFragment", lambda: client.delete_fragment("1"), 1),
        ("DeleteSession", lambda: client.delete_session("lab", "r"), 1),
    ]
    for method, call, attempts in calls:
        rec.calls.clear()
        with pytest.raises(grpc.RpcError) as err:
            call()
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE
        assert [m for m, _ in rec.calls] == [method] * attempts, method
        assert all(t is not None and 0 < t <= 2.5 for _, t in rec.calls)  # a deadline on every attempt


def test_deadlines_and_no_retry_of_a_refusal(server) -> None:  # noqa: ANN001
    client, rec = _client(server.target, max_message_bytes=server.settings.max_message_bytes)
    fragment = make_fragment(make_room(0, n=6), range(6), key="k")
    client.upload(fragment)
    client.match(fragment, map_id="lab", top_k=2, timeout=7)
    client.unified_graph("lab")
    with pytest.raises(grpc.RpcError):
        client.get_fragment("424242")  # NOT_FOUND is an answer: never retried
    assert [m for m, _ in rec.calls] == ["UploadFragment", "MatchNodes", "GetUnifiedGraph", "GetFragment"]
    assert [t for _, t in rec.calls] == [pytest.approx(2.5, abs=0.1), pytest.approx(7, abs=0.1),
                                         pytest.approx(2.5, abs=0.1), pytest.approx(2.5, abs=0.1)]


def test_large_fragments_are_streamed(tmp_path, baseline_encoder) -> None:  # noqa: ANN001
    import numpy as np

    from sgalign_client.fragment import Node

    from map_fixtures import running_server, sqlite_settings

    with running_server(sqlite_settings(tmp_path / "d", max_message_bytes=200_000), baseline_encoder) as r:
        client, rec = _client(r.target, max_message_bytes=200_000, chunk_bytes=50_000)
        big = Node(id="wall", points=np.random.default_rng(0).random((20_000, 3), dtype=np.float32))
        reply = client.upload(make_fragment(make_room(1, n=3), range(3)).replace(
            nodes=make_fragment(make_room(1, n=3), range(3)).nodes + (big,)), key="big")
        assert reply.created and [m for m, _ in rec.calls] == ["UploadFragmentStream"]
        client.upload(make_fragment(make_room(1, n=3), range(3)), key="small")
        assert [m for m, _ in rec.calls][-1] == "UploadFragment"


def test_bad_counts_are_refused_before_any_call() -> None:
    client, rec = _client(_dead_target())
    fragment = make_fragment(make_room(0, n=4), range(4), key="k")
    for call, name in ((lambda: client.match(fragment, top_k=-1), "top_k"),
                       (lambda: client.match(fragment, top_k=2.5), "top_k"),
                       (lambda: client.overlap(fragment, max_results=-3), "max_results"),
                       (lambda: client.unified_graph("lab", page_size=True), "page_size")):
        with pytest.raises(ValueError, match=rf"^{name}: must be an integer >= 0"):
            call()
    assert rec.calls == []
