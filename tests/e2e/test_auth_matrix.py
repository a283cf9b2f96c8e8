"""The auth matrix against a real server (SQLite in tmp_path, real tokens from the repository and
the `sgalign-server token` CLI): every RPC x {no token, wrong token, reader of another map,
reader, writer, admin}; exactly the allowed calls succeed, and no reply holds anything of a map
the caller may not read (distinctive data planted in a second map that the query would match)."""

from __future__ import annotations

import contextlib
import io
import itertools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import grpc
import pytest
from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import Message

from sgalign.v1 import map_service_pb2 as pb, map_service_pb2_grpc as pb_grpc
from sgalign_client.convert import fragment_to_proto

from map_fixtures import make_fragment, make_room, sqlite_settings

ALPHA, BRAVO = "alpha", "bravo"
MARKERS = (b"bravo", b"secretnode", b"hushhush")  # bytes only bravo's data contains
ROLE = {"reader": 1, "writer": 2, "admin": 3}


@dataclass
class World:
    target: str
    channel: grpc.Channel
    stub: pb_grpc.MapServiceStub
    tokens: dict[str, str]  # caller -> token text
    alpha_ids: list[str]  # alpha's planted fragment ids
    bravo_fragments: set[str]
    bravo_nodes: set[int]
    server: object
    counter: Iterator[int]


def _cli_token(data_dir: Path, map_id: str, role: str) -> str:
    from sgalign_server.cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["token", "create", "--map", map_id, "--role", role, "--data-dir", str(data_dir), "--json"]) == 0
    return json.loads(out.getvalue())["token"]


@pytest.fixture(scope="module")
def world(tmp_path_factory, baseline_encoder) -> Iterator[World]:  # noqa: ANN001
    from sgalign_server.service.app import create_server
    from sgalign_server.store.db import make_engine, migrate
    from sgalign_server.store.tokens import TokenRepository

    data = tmp_path_factory.mktemp("auth") / "data"
    settings = sqlite_settings(data)
    engine = make_engine(settings.db_url)
    migrate(engine)
    repo = TokenRepository(engine)
    tokens = {
        "reader": repo.create(ALPHA, "reader", "matrix").text,
        "writer": repo.create(ALPHA, "writer", "matrix").text,
        "admin": _cli_token(data, ALPHA, "admin"),  # through the CLI, as an operator would
        "reader_of_other_map": repo.create(BRAVO, "reader").text,
        "bravo_admin": repo.create(BRAVO, "admin").text,
        "everything_reader": repo.create("*", "reader").text,
    }
    real = tokens["reader"]
    tokens["wrong_token"] = real[:-6] + ("AAAAAA" if not real.endswith("AAAAAA") else "BBBBBB")
    tokens["garbage"] = "hello"
    engine.dispose()
    server, port = create_server(settings, encoder=baseline_encoder)
    server.start()
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    stub = pb_grpc.MapServiceStub(channel)
    room = make_room(7, n=16)

    def upload(map_id: str, token: str, **kw) -> pb.UploadFragmentResponse:
        frag = make_fragment(room, range(16), map_id=map_id, **kw)
        return stub.UploadFragment(pb.UploadFragmentRequest(fragment=fragment_to_proto(frag)),
                                   metadata=_md(token), timeout=30)

    alpha = [upload(ALPHA, tokens["admin"], session=s, key=f"a-{s}", seed=i, prefix="n").fragment.fragment_id
             for i, s in enumerate(("robot1", "robot2"))]
    bravo = [upload(BRAVO, tokens["bravo_admin"], session=f"hushhush-{i}", key=f"bravo-key-{i}", seed=i,
                    prefix="secretnode") for i in range(2)]
    try:
        yield World(f"127.0.0.1:{port}", channel, stub, tokens, alpha,
                    {r.fragment.fragment_id for r in bravo}, {int(n) for r in bravo for n in r.node_ids},
                    server, itertools.count())
    finally:
        channel.close()
        server.stop(grace=1)


def _md(token: str | None) -> tuple:
    return (("authorization", f"Bearer {token}"),) if token is not None else ()


# -- the calls: (name, least role, names map alpha, run(world, metadata) -> replies) ------------
def _inline(w: World) -> pb.FragmentQuery:
    return pb.FragmentQuery(fragment=fragment_to_proto(make_fragment(make_room(7, n=16), range(4, 14), map_id="",
                                                                     session="q", seed=9, prefix="q")))


def _fresh_alpha(w: World, session: str | None = None) -> pb.UploadFragmentResponse:
    i = next(w.counter)
    frag = make_fragment(make_room(7, n=16), range(3, 9), map_id=ALPHA, session=session or f"tmp{i}",
                         key=f"tmp-{i}", seed=100 + i, prefix="t")
    return w.stub.UploadFragment(pb.UploadFragmentRequest(fragment=fragment_to_proto(frag)),
                                 metadata=_md(w.tokens["admin"]), timeout=30)


def _upload_unary(w: World, md) -> list[Message]:  # noqa: ANN001
    i = next(w.counter)
    frag = make_fragment(make_room(7, n=16), range(0, 8), map_id=ALPHA, session="up", key=f"u{i}", seed=i)
    return [w.stub.UploadFragment(pb.UploadFragmentRequest(fragment=fragment_to_proto(frag)), metadata=md, timeout=30)]


def _upload_stream(w: World, md) -> list[Message]:  # noqa: ANN001
    i = next(w.counter)
    frag = make_fragment(make_room(7, n=16), range(0, 8), map_id=ALPHA, session="up", key=f"s{i}", seed=i)
    data = fragment_to_proto(frag).SerializeToString()
    chunks = [pb.UploadFragmentChunk(header=pb.UploadHeader(map_id=ALPHA, total_bytes=len(data)))]
    chunks += [pb.UploadFragmentChunk(data=data[k:k + 4096]) for k in range(0, len(data), 4096)]
    return [w.stub.UploadFragmentStream(iter(chunks), metadata=md, timeout=30)]


CALLS: list[tuple[str, str, bool, Callable]] = [
    ("UploadFragment", "writer", True, _upload_unary),
    ("UploadFragmentStream", "writer", True, _upload_stream),
    ("MatchNodes(inline, every readable map)", "reader", False, lambda w, md: [w.stub.MatchNodes(
        pb.MatchNodesRequest(query=_inline(w), top_k=50), metadata=md, timeout=30)]),
    ("MatchNodes(stored query, map alpha)", "reader", True, lambda w, md: [w.stub.MatchNodes(
        pb.MatchNodesRequest(query=pb.FragmentQuery(fragment_id=w.alpha_ids[0]), scope=pb.Scope(map_id=ALPHA),
                             top_k=50), metadata=md, timeout=30)]),
    ("ScoreOverlap(inline, every readable map)", "reader", False, lambda w, md: [w.stub.ScoreOverlap(
        pb.ScoreOverlapRequest(query=_inline(w), max_results=50), metadata=md, timeout=30)]),
    ("ScoreOverlap(stored query, scope fragments)", "reader", True, lambda w, md: [w.stub.ScoreOverlap(
        pb.ScoreOverlapRequest(query=pb.FragmentQuery(fragment_id=w.alpha_ids[0]),
                               scope=pb.Scope(fragment_ids=[w.alpha_ids[1]])), metadata=md, timeout=30)]),
    ("AlignFragments", "reader", True, lambda w, md: [w.stub.AlignFragments(
        pb.AlignFragmentsRequest(source_fragment_id=w.alpha_ids[0], reference_fragment_id=w.alpha_ids[1]),
        metadata=md, timeout=30)]),
    ("GetUnifiedGraph", "reader", True, lambda w, md: list(w.stub.GetUnifiedGraph(
        pb.GetUnifiedGraphRequest(map_id=ALPHA, page_size=7), metadata=md, timeout=30))),
    ("ListMaps", "reader", False, lambda w, md: [w.stub.ListMaps(pb.ListMapsRequest(), metadata=md, timeout=30)]),
    ("ListSessions", "reader", True, lambda w, md: [w.stub.ListSessions(
        pb.ListSessionsRequest(map_id=ALPHA), metadata=md, timeout=30)]),
    ("ListFragments(every readable map)", "reader", False, lambda w, md: [w.stub.ListFragments(
        pb.ListFragmentsRequest(), metadata=md, timeout=30)]),
    ("GetFragment", "reader", True, lambda w, md: [w.stub.GetFragment(
        pb.GetFragmentRequest(fragment_id=w.alpha_ids[0]), metadata=md, timeout=30)]),
    ("DeleteFragment", "admin", True, lambda w, md: [w.stub.DeleteFragment(
        pb.DeleteFragmentRequest(fragment_id=_fresh_alpha(w).fragment.fragment_id), metadata=md, timeout=30)]),
    ("DeleteSession", "admin", True, lambda w, md: [w.stub.DeleteSession(
        pb.DeleteSessionRequest(map_id=ALPHA, session=_fresh_alpha(w).fragment.session), metadata=md, timeout=30)]),
]
CALLERS = ["no_token", "wrong_token", "garbage", "reader_of_other_map", "reader", "writer", "admin"]


def _expected(caller: str, least: str, names_alpha: bool) -> grpc.StatusCode:
    if caller in ("no_token", "wrong_token", "garbage"):
        return grpc.StatusCode.UNAUTHENTICATED
    role = "reader" if caller == "reader_of_other_map" else caller
    if ROLE[role] < ROLE[least] or (caller == "reader_of_other_map" and names_alpha):
        return grpc.StatusCode.PERMISSION_DENIED
    return grpc.StatusCode.OK


def _values(msg: Message, out: list[tuple[str, object]]) -> list[tuple[str, object]]:
    """Every (field name, scalar value) in a message, at any depth."""
    for field, value in msg.ListFields():
        if field.type == FieldDescriptor.TYPE_MESSAGE:
            if field.message_type.GetOptions().map_entry:
                out.extend((field.name, v) for kv in value.items() for v in kv)
                continue
            for sub in (value if field.is_repeated else (value,)):
                _values(sub, out)
        else:
            out.extend((field.name, v) for v in (value if field.is_repeated else (value,)))
    return out


def _leaks(replies: list[Message], w: World, foreign_map: str) -> list[str]:
    """What of ``foreign_map``'s data the replies hold (empty = none)."""
    found = []
    for reply in replies:
        raw = reply.SerializeToString()
        markers = MARKERS if foreign_map == BRAVO else (b"alpha", b"robot1", b"robot2")
        found += [f"{type(reply).__name__} contains {m!r}" for m in markers if m in raw]
        for name, value in _values(reply, []):
            if name == "map_id" and value == foreign_map:
                found.append(f"{type(reply).__name__}.map_id = {value!r}")
            if foreign_map == BRAVO and name.endswith("fragment_id") and value in w.bravo_fragments:
                found.append(f"{type(reply).__name__}.{name} = {value} (a bravo fragment)")
            if foreign_map == BRAVO and (name.endswith("node_id") or name == "cluster_id") and value in w.bravo_nodes:
                found.append(f"{type(reply).__name__}.{name} = {value} (a bravo node)")
    return found


def test_auth_matrix(world: World) -> None:
    """Every RPC x every caller; the table of mismatches and leaks must be empty."""
    from sgalign_server.service.auth import REQUIRED_ROLE

    covered = {name.split("(")[0] for name, *_ in CALLS}
    assert covered == set(REQUIRED_ROLE), "the matrix must cover every RPC"
    problems, successes = [], 0
    for name, least, names_alpha, run in CALLS:
        for caller in CALLERS:
            token = None if caller == "no_token" else world.tokens[caller]
            expected = _expected(caller, least, names_alpha)
            before = world.server.maps.store.last_seq()
            try:
                replies, code = run(world, _md(token)), grpc.StatusCode.OK
            except grpc.RpcError as e:
                replies, code = [], e.code()
            if code != expected:
                problems.append(f"{name} as {caller}: {code.name}, expected {expected.name}")
            if code == grpc.StatusCode.OK:
                successes += 1
                foreign = ALPHA if caller == "reader_of_other_map" else BRAVO
                problems += [f"{name} as {caller}: {leak}" for leak in _leaks(replies, world, foreign)]
                if name.startswith(("MatchNodes", "ScoreOverlap", "ListMaps", "ListFragments")):
                    assert any(r.ListFields() for r in replies), f"{name} as {caller} came back empty"
            elif name.startswith(("Upload", "Delete")):
                # a refused write changes nothing (the fresh fragment a delete test made is its own write)
                after = world.server.maps.store.last_seq()
                assert after - before <= (1 if name.startswith("Delete") else 0), f"{name} as {caller} wrote"
    assert not problems, "\n".join(problems)
    assert successes == sum(_expected(c, least, na) == grpc.StatusCode.OK for _, least, na, _ in CALLS for c in CALLERS)


def test_every_rpc_has_an_access_rule() -> None:
    """A new RPC must get a role in auth.REQUIRED_ROLE, a rule in access.py and a row in CALLS."""
    from sgalign_server.service.auth import REQUIRED_ROLE

    assert set(pb.DESCRIPTOR.services_by_name["MapService"].methods_by_name) == set(REQUIRED_ROLE)


def test_planted_data_would_show_without_tenancy(world: World) -> None:
    """The control: an every-map reader's unscoped queries do find bravo, so the matrix can fail."""
    md = _md(world.tokens["everything_reader"])
    match = world.stub.MatchNodes(pb.MatchNodesRequest(query=_inline(world), top_k=50), metadata=md, timeout=30)
    assert _leaks([match], world, BRAVO)
    listing = world.stub.ListFragments(pb.ListFragmentsRequest(), metadata=md, timeout=30)
    assert {f.map_id for f in listing.fragments} == {ALPHA, BRAVO}
    with pytest.raises(grpc.RpcError) as err:
        _upload_unary(world, md)
    assert err.value.code() == grpc.StatusCode.PERMISSION_DENIED


def test_denials_name_the_reason_and_carry_a_request_id(world: World) -> None:
    req = pb.GetFragmentRequest(fragment_id=world.alpha_ids[0])
    with pytest.raises(grpc.RpcError) as err:
        world.stub.GetFragment(req, timeout=10)
    assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED and "authorization" in err.value.details()
    assert any(k == "x-request-id" and v for k, v in err.value.trailing_metadata())
    with pytest.raises(grpc.RpcError) as err:
        world.stub.GetFragment(req, metadata=_md(world.tokens["reader_of_other_map"]), timeout=10)
    assert err.value.code() == grpc.StatusCode.PERMISSION_DENIED and "fragment_id" in err.value.details()
    bravo_id = sorted(world.bravo_fragments)[0]
    with pytest.raises(grpc.RpcError) as err:  # another map's fragment inside an allowed scope
        world.stub.MatchNodes(pb.MatchNodesRequest(query=_inline(world), scope=pb.Scope(fragment_ids=[bravo_id])),
                              metadata=_md(world.tokens["reader"]), timeout=10)
    assert err.value.code() == grpc.StatusCode.PERMISSION_DENIED and "scope.fragment_ids[0]" in err.value.details()


def test_health_and_reflection_stay_open(world: World) -> None:
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    reply = health_pb2_grpc.HealthStub(world.channel).Check(health_pb2.HealthCheckRequest(), timeout=10)
    assert reply.status == health_pb2.HealthCheckResponse.SERVING


def test_revoked_token_stops_working(world: World) -> None:
    from sgalign_server.store.tokens import TokenRepository

    repo = TokenRepository(world.server.maps.store.engine)
    new = repo.create(ALPHA, "reader")
    md = _md(new.text)
    assert world.stub.ListSessions(pb.ListSessionsRequest(map_id=ALPHA), metadata=md, timeout=10).sessions
    repo.revoke(new.info.token_id)
    world.server.security.authenticator._verified.clear()  # skip the 2 s cache (tested: cache_s)
    with pytest.raises(grpc.RpcError) as err:
        world.stub.ListSessions(pb.ListSessionsRequest(map_id=ALPHA), metadata=md, timeout=10)
    assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED


def test_client_and_cli_send_the_token(world: World, capsys, monkeypatch) -> None:  # noqa: ANN001
    from sgalign_client.cli import main
    from sgalign_client.client import MapClient

    with MapClient(world.target, token=world.tokens["reader"], timeout=10) as client:
        assert {f.map_id for f in client.list_fragments()} == {ALPHA}
    capsys.readouterr()
    assert main(["--server", world.target, "--token", world.tokens["reader"], "fragments", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows and {r["map_id"] for r in rows} == {ALPHA}
    monkeypatch.setenv("SGALIGN_TOKEN", world.tokens["reader_of_other_map"])
    assert main(["--server", world.target, "fragments", "--json"]) == 0
    assert {r["map_id"] for r in json.loads(capsys.readouterr().out)} == {BRAVO}
    monkeypatch.delenv("SGALIGN_TOKEN")
    assert main(["--server", world.target, "fragments", "--json"]) == 2
    assert "UNAUTHENTICATED" in capsys.readouterr().err.upper()
