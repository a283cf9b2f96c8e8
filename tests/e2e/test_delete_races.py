"""Deletes that land while an upload or a map build is under way, on a real server (SQLite file):
a fragment deleted between its upload's commit and its merge never enters the map; a map built
while one of its fragments is deleted skips it; an upload whose keyed original was deleted since
it was found stores it anew. Each race is made deterministic by running the delete inside a
wrapper of the real step it must land before."""

from __future__ import annotations

import grpc
import pytest

from map_fixtures import make_fragment, make_room, running_server, sqlite_settings
from sgalign_server.matching.baseline import BaselineEncoder
from sgalign_server.store.errors import NotFound

ROOM = make_room(70, n=12, points=16)


def _graph_fragments(client) -> set[str]:  # noqa: ANN001 - MapClient
    return {p.fragment_id for p in client.unified_graph("lab").poses}


@pytest.mark.parametrize("merge_process", [0, 1], ids=["merge in process", "merge child"])
def test_a_fragment_deleted_before_its_merge_never_enters_the_map(tmp_path, merge_process) -> None:
    with running_server(sqlite_settings(tmp_path / "data", merge_process=merge_process), BaselineEncoder()) as r:
        maps = r.server.maps
        first = r.client.upload(make_fragment(ROOM, range(0, 8), session="s1", key="a", seed=1))
        follow, deleted = maps._follow_other_processes, []

        def delete_then_follow() -> None:  # under the upload's map lock: committed, not merged yet
            if not deleted:
                deleted.extend(maps.delete_session("lab", "s2"))
            follow()

        maps._follow_other_processes = delete_then_follow
        with pytest.raises(grpc.RpcError) as err:
            r.client.upload(make_fragment(ROOM, range(3, 10), session="s2", key="b", seed=2))
        maps._follow_other_processes = follow
        assert err.value.code() == grpc.StatusCode.NOT_FOUND
        assert f"fragment {deleted[0]} was deleted before it was merged" in err.value.details()
        assert [f.fragment_id for f in r.client.list_fragments("lab")] == [first.fragment.fragment_id]
        assert _graph_fragments(r.client) == {first.fragment.fragment_id}
        with pytest.raises(grpc.RpcError) as gone:  # nothing of it is kept in the server's caches
            r.client.align(deleted[0], first.fragment.fragment_id)
        assert gone.value.code() == grpc.StatusCode.NOT_FOUND

        again = r.client.upload(make_fragment(ROOM, range(3, 10), session="s2", key="b", seed=2))
        assert again.created and _graph_fragments(r.client) == {first.fragment.fragment_id, again.fragment.fragment_id}


def test_a_map_built_while_one_of_its_fragments_is_deleted_skips_it(tmp_path) -> None:
    with running_server(sqlite_settings(tmp_path / "data"), BaselineEncoder()) as r:
        maps = r.server.maps
        ids = [r.client.upload(make_fragment(ROOM, range(k, k + 7), session=f"s{k}", key=f"k{k}", seed=k)).fragment.fragment_id
               for k in range(3)]
        maps.record_writer.flush(10)
        assert maps.merger.forget_stale([("add", "lab", 10_000)]) == ["lab"]  # as after another replica's write
        load, victim = maps.merger._load, int(ids[1])

        def load_after_a_delete(fragment_id: int):  # noqa: ANN202 - the build lists, then loads one by one
            if fragment_id == victim and maps.merger._load is load_after_a_delete:
                maps.merger._load = load
                maps.store.delete_fragment(victim)
            return load(fragment_id)

        maps.merger._load = load_after_a_delete
        maps._cache = type(maps._cache)(100)
        third = r.client.upload(make_fragment(ROOM, range(4, 11), session="s9", key="c", seed=9))  # builds the map
        assert maps.merger._load is load
        assert third.created and _graph_fragments(r.client) == {ids[0], ids[2], third.fragment.fragment_id}


def test_an_upload_whose_keyed_original_was_deleted_meanwhile_stores_it_anew(tmp_path) -> None:
    with running_server(sqlite_settings(tmp_path / "data"), BaselineEncoder()) as r:
        maps = r.server.maps
        fragment = make_fragment(ROOM, range(0, 8), session="s1", key="a", seed=1)
        original = r.client.upload(fragment).fragment.fragment_id
        find = maps.store.find_by_key

        def find_then_delete(map_id: str, key: str):  # noqa: ANN202 - found, then deleted before the replay
            found = find(map_id, key)
            maps.store.find_by_key = find
            maps.delete_fragment(str(found.fragment_id))
            return found

        maps.store.find_by_key = find_then_delete
        again = r.client.upload(fragment)
        assert again.created and again.fragment.fragment_id != original
        assert _graph_fragments(r.client) == {again.fragment.fragment_id}
        with pytest.raises(NotFound):
            maps.store.get_fragment(int(original))
