"""Property-based fuzzing of every RPC against a real server (SQLite in tmp_path): random and
malformed requests (also raw bytes) get only documented status codes, the store is unchanged by
every rejected call, and the server keeps serving. 300 calls here; benchmarks/fuzz_rpc.py runs
10,000."""

from __future__ import annotations

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from hypothesis import HealthCheck, given, settings

from sgalign.v1 import map_service_pb2 as pb

from fuzz_cases import ALLOWED_WITH_TOKEN, KIND, FuzzTally, cases, run_case
from map_fixtures import running_server, sqlite_settings

CALLS = 300


def test_fuzz_every_rpc(tmp_path, baseline_encoder) -> None:  # noqa: ANN001
    tally = FuzzTally()
    with running_server(sqlite_settings(tmp_path / "data"), baseline_encoder) as r:
        channel = grpc.insecure_channel(r.target)
        store = r.server.maps.store

        @settings(max_examples=CALLS, deadline=None, database=None, derandomize=True,
                  suppress_health_check=list(HealthCheck))
        @given(cases())
        def fuzz(case) -> None:  # noqa: ANN001
            run_case(channel, store, case, tally)

        fuzz()
        health = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=10)
        assert health.status == health_pb2.HealthCheckResponse.SERVING
        assert pb.ListMapsResponse.FromString(channel.unary_unary("/sgalign.v1.MapService/ListMaps")(
            b"", timeout=10)) is not None
        channel.close()
    assert tally.calls >= CALLS * 0.9
    methods = {m for m, _ in tally.codes}
    assert methods == set(KIND), f"not fuzzed: {set(KIND) - methods}"
    assert any(code == "OK" for _, code in tally.codes), "some random calls should succeed"
    assert not tally.unexpected, tally.unexpected[:10]
    assert not tally.store_changed, tally.store_changed[:10]


def test_non_ascii_digit_ids_are_not_found(server) -> None:  # noqa: ANN001
    """Found by the fuzzer: "²".isdigit() is True but int("²") fails (was INTERNAL)."""
    for text in ("²", "٣", "1²"):
        for call in (lambda: server.client.get_fragment(text), lambda: server.client.delete_fragment(text),
                     lambda: server.client.align(text, "1")):
            try:
                call()
            except grpc.RpcError as e:
                assert e.code() == grpc.StatusCode.NOT_FOUND, (text, e.code(), e.details())
            else:
                raise AssertionError(f"{text!r} was accepted as a fragment id")


def test_fuzz_with_a_one_map_token(tmp_path, baseline_encoder) -> None:  # noqa: ANN001
    """The same cases through the auth and tenancy path (a writer of map "lab"): only documented
    codes (PERMISSION_DENIED too); a reply naming another map would be INTERNAL, so none leaked."""
    from sgalign_server.store.db import make_engine, migrate
    from sgalign_server.store.tokens import TokenRepository

    config = sqlite_settings(tmp_path / "data")
    engine = make_engine(config.db_url)
    migrate(engine)
    md = (("authorization", f"Bearer {TokenRepository(engine).create('lab', 'writer').text}"),)
    engine.dispose()
    tally = FuzzTally()
    with running_server(config, baseline_encoder) as r:
        channel = grpc.insecure_channel(r.target)

        @settings(max_examples=150, deadline=None, database=None, derandomize=True,
                   suppress_health_check=list(HealthCheck))
        @given(cases())
        def fuzz(case) -> None:  # noqa: ANN001
            run_case(channel, r.server.maps.store, case, tally, metadata=md, allowed=ALLOWED_WITH_TOKEN)

        fuzz()
        # found by the 10,000-call run with a token: a first chunk that does not parse was UNKNOWN
        raw = channel.stream_unary("/sgalign.v1.MapService/UploadFragmentStream")
        try:
            raw(iter([b"\xff\xff\xff"]), metadata=md, timeout=10)
        except grpc.RpcError as e:
            assert e.code() == grpc.StatusCode.INVALID_ARGUMENT, e.details()
        else:
            raise AssertionError("a malformed chunk was accepted")
        channel.close()
    assert any(code == "PERMISSION_DENIED" for _, code in tally.codes)
    assert any(code == "OK" for _, code in tally.codes)
    assert not tally.unexpected, tally.unexpected[:10]
    assert not tally.store_changed, tally.store_changed[:10]
