"""A deletion that cuts the map in two relinks what the data still join: the fragments that lost a
link verify their candidates in the other pieces again, the map is one piece with the objects of
a fresh build of what is left, and a restart (the merge records) gives the same graph."""

from __future__ import annotations

import pytest

from map_fixtures import make_fragment, make_room, running_server, sqlite_settings
from sgalign_server.matching.baseline import BaselineEncoder
from sgalign_server.matching.global_map import MapState

SPANS = {"A": range(0, 12), "B": range(4, 18), "C": range(4, 18), "D": range(3, 16)}


def _fragments(seed: int) -> dict:
    room = make_room(seed, n=24)
    return {k: make_fragment(room, list(s), session=k, key=k, seed=i, prefix=f"{k}_") for i, (k, s) in enumerate(SPANS.items())}


def _graph(client) -> tuple[set, list]:  # noqa: ANN001 - MapClient
    graph = client.unified_graph("lab")
    return ({p.component for p in graph.poses},
            sorted(tuple(sorted((m.fragment_id, m.node_key) for m in n.members)) for n in graph.nodes))


def test_the_map_state_relinks_after_a_bridge_is_deleted() -> None:
    frags, enc = _fragments(0), BaselineEncoder()
    vecs = {k: enc.encode(f) for k, f in frags.items()}
    state, fresh = MapState(), MapState()
    for k in "ABCD":
        state.add(k, frags[k], vecs[k])
    assert {lk.source for lk in state.links} | {lk.reference for lk in state.links} >= {"B"}
    made = state.remove(["B"])
    assert made and all("B" not in (lk.source, lk.reference) for lk in made)
    for k in "ACD":
        fresh.add(k, frags[k], vecs[k])
    assert set(state.poses().components.values()) == {0}
    assert len(state.unified_graph(False).nodes) == len(fresh.unified_graph(False).nodes)


@pytest.mark.parametrize("seed,merge_process", [(0, 0), (1, 0), (2, 0), (2, 1)])
def test_a_deleted_bridge_leaves_one_map_that_survives_a_restart(tmp_path, seed, merge_process) -> None:
    frags = _fragments(seed)
    settings = sqlite_settings(tmp_path / "data", merge_process=merge_process)
    with running_server(settings, BaselineEncoder()) as r:
        ids = {k: r.client.upload(frags[k]).fragment.fragment_id for k in "ABCD"}
        r.client.delete_fragment(ids["B"])
        components, nodes = _graph(r.client)
        r.server.maps.record_writer.flush(10)
    assert components == {0}
    with running_server(sqlite_settings(tmp_path / "fresh"), BaselineEncoder()) as r:
        for k in "ACD":
            r.client.upload(frags[k])
        _, fresh = _graph(r.client)
    assert len(nodes) == len(fresh)
    with running_server(sqlite_settings(tmp_path / "data"), BaselineEncoder()) as r:  # rebuilt from the merge records
        assert r.server.maps.merger.warm(["lab"]) == ["lab"] and r.server.maps.merger.replayed("lab") == 3
        assert _graph(r.client) == (components, nodes)
