"""The unified graph does not depend on the upload order when an upload has more partners than
``MergeConfig.max_links`` in more than one piece of the map: once it has its links, a candidate
in a piece it has not joined is still verified (the map state alone, with the rooms of the e2e
fixtures; no server)."""

from __future__ import annotations

import numpy as np
import pytest

from map_fixtures import make_fragment, make_room
from sgalign_server.matching.baseline import BaselineEncoder
from sgalign_server.matching.global_map import MapState

SPANS = (range(0, 10), range(6, 16), range(12, 22), range(16, 24), range(0, 4), range(2, 12))


def _graph(state: MapState) -> tuple[list, list]:
    graph = state.unified_graph(fuse_geometry=False)
    key = {n.id: tuple(sorted((m.fragment, m.index) for m in n.members)) for n in graph.nodes}
    return sorted(key.values()), sorted((key[e.source], key[e.target], e.relations) for e in graph.edges)


@pytest.mark.parametrize("seed", [2, 5, 6])
def test_upload_order_does_not_split_the_map(seed) -> None:
    room = make_room(seed, n=24)
    frags = {f"f{k}": make_fragment(room, list(s), seed=k, prefix=f"f{k}_") for k, s in enumerate(SPANS)}
    enc = BaselineEncoder()
    vecs = {k: enc.encode(f) for k, f in frags.items()}
    names = list(frags)
    rng = np.random.default_rng(0)
    orders = [names, names[::-1], ["f3", "f2", "f5", "f4", "f0", "f1"]] + [list(rng.permutation(names)) for _ in range(5)]
    graphs = []
    for order in orders:
        state = MapState()
        for name in order:
            state.add(name, frags[name], vecs[name])
        graphs.append(_graph(state))
        assert len(set(state.poses().components.values())) == 1, order  # one piece: every fragment posed
    assert all(g == graphs[0] for g in graphs)
