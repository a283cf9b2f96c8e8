"""Concurrent uploads against a real server (group-committed store): every acknowledged upload is
stored exactly once, idempotency by key holds among concurrent uploads, and a restart on the same
data finds all of it. On a SQLite file and on the real PostgreSQL."""

from __future__ import annotations

import threading

import grpc
import pytest

from sgalign_client.client import MapClient

from map_fixtures import make_fragment, make_room, running_server, sqlite_settings

CLIENTS = 16


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def settings(request, tmp_path):  # noqa: ANN001, ANN201
    if request.param == "sqlite":
        return sqlite_settings(tmp_path / "data", workers=CLIENTS)
    return sqlite_settings(tmp_path / "data", workers=CLIENTS, db=request.getfixturevalue("postgres_url"))


def test_concurrent_uploads_are_stored_once_and_survive_a_restart(settings, baseline_encoder) -> None:  # noqa: ANN001
    rooms = [make_room(40 + m, n=10, points=16) for m in range(4)]
    same = make_fragment(rooms[0], range(0, 8), map_id="m0", session="shared", key="same", seed=99)
    other_content = make_fragment(rooms[1], range(0, 8), map_id="m1", session="shared", key="clash", seed=98)
    clash = [other_content, other_content.replace(nodes=other_content.nodes[:6], edges=other_content.edges[:5])]
    acked: dict[str, tuple] = {}  # key -> (reply, fragment)
    same_replies: list = []
    clash_outcomes: list = []
    errors: list[BaseException] = []
    lock = threading.Lock()
    with running_server(settings, baseline_encoder) as r:
        barrier = threading.Barrier(CLIENTS)

        def client_thread(c: int) -> None:
            try:
                with MapClient(r.target, timeout=60) as client:
                    barrier.wait()
                    for i in range(2):
                        f = make_fragment(rooms[c % 4], range(i, i + 7), map_id=f"m{c % 4}", session=f"robot{c}",
                                          key=f"c{c}-{i}", seed=c * 10 + i)
                        reply = client.upload(f)
                        with lock:
                            acked[f.key] = (reply, f)
                    if c < 4:  # the same key and content from four clients at once
                        reply = client.upload(same)
                        with lock:
                            same_replies.append(reply)
                    elif c < 6:  # one key, two contents
                        try:
                            reply = client.upload(clash[c - 4])
                            with lock:
                                clash_outcomes.append((c - 4, reply))
                        except grpc.RpcError as exc:
                            with lock:
                                clash_outcomes.append((c - 4, exc.code()))
            except BaseException as exc:  # noqa: BLE001 - reported below
                errors.append(exc)

        threads = [threading.Thread(target=client_thread, args=(c,)) for c in range(CLIENTS)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=300)
        assert not errors, errors
        assert len(acked) == 2 * CLIENTS and all(reply.created for reply, _ in acked.values())
        assert len({reply.fragment.fragment_id for reply, _ in acked.values()}) == 2 * CLIENTS
        assert len(same_replies) == 4 and sum(rp.created for rp in same_replies) == 1
        assert len({rp.fragment.fragment_id for rp in same_replies}) == 1
        assert list(same_replies[0].node_ids) == list(same_replies[-1].node_ids)
        won = [(i, o) for i, o in clash_outcomes if not isinstance(o, grpc.StatusCode)]
        lost = [o for _, o in clash_outcomes if isinstance(o, grpc.StatusCode)]
        assert len(won) == 1 and won[0][1].created and lost == [grpc.StatusCode.ALREADY_EXISTS]
        listed = r.client.list_fragments()
        assert len(listed) == 2 * CLIENTS + 2
        seqs = sorted(f.seq for f in listed)
        assert len(set(seqs)) == len(seqs)
        store = r.server.maps.store
        assert store._group is not None and store._group.items >= len(listed)
        print(f"group commit: {store._group.items} uploads in {store._group.commits} transactions")

    with running_server(settings, baseline_encoder) as r:  # a stop and a start on the same data
        listed = {f.fragment_id: f for f in r.client.list_fragments()}
        expected = {reply.fragment.fragment_id for reply, _ in acked.values()}
        expected |= {same_replies[0].fragment.fragment_id, won[0][1].fragment.fragment_id}
        assert set(listed) == expected  # exactly the acknowledged ones, each once
        for reply, f in acked.values():
            info, back, node_ids = r.client.get_fragment(reply.fragment.fragment_id)
            assert back == f and node_ids == list(reply.node_ids) and info.seq == reply.fragment.seq
        _, back, _ = r.client.get_fragment(won[0][1].fragment.fragment_id)
        assert back == clash[won[0][0]]
        # the index holds every stored node again (snapshot + replay of the group-committed changes)
        assert len(r.server.maps.index) == sum(f.num_nodes for f in listed.values())
        reply, f = acked["c3-1"]
        assert not r.client.upload(f).created  # idempotent after the restart
