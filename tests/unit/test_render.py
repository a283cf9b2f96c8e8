"""Exports of the unified graph: JSON, spark_dsg (loads in spark_dsg), PLY coloured by node, PNG."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sgalign_server.data.scenarios import cut_scenario
from sgalign_server.data.synthetic import generate_scenes
from sgalign_server.matching.baseline import BaselineEncoder
from sgalign_server.matching.global_map import MapState
from sgalign_client.map_picture import cluster_colours, footprint
from sgalign_server import render


@pytest.fixture(scope="module")
def merged():
    sc = cut_scenario(generate_scenes(2, 2)[0], 3, np.random.default_rng(2))
    enc = BaselineEncoder()
    state = MapState()
    for k, f in enumerate(sc.fragments):
        state.add(f"f{k}", f, enc.encode(f), order_key=f.key)
    return state, state.unified_graph()


def test_json_lists_nodes_members_edges_and_poses(tmp_path, merged):
    state, g = merged
    data = json.loads(render.write_json(g, tmp_path / "m.json", state.poses().poses).read_text())
    assert len(data["nodes"]) == len(g.nodes) and len(data["edges"]) == len(g.edges)
    assert sum(len(n["members"]) for n in data["nodes"]) == sum(len(state.fragment(f).nodes) for f in state.fragments)
    assert set(data["poses"]) == {"f0", "f1", "f2"}


def test_spark_dsg_export_loads_in_spark_dsg(tmp_path, merged):
    spark_dsg = pytest.importorskip("spark_dsg")
    _, g = merged
    path = render.write_spark_dsg(g, tmp_path / "m_dsg.json")
    assert spark_dsg.DynamicSceneGraph.load(str(path)).num_nodes() >= len(g.nodes)


def test_ply_holds_every_fused_point_coloured_by_node(tmp_path, merged):
    from plyfile import PlyData

    _, g = merged
    v = PlyData.read(str(render.write_ply(g, tmp_path / "m.ply")))["vertex"]
    assert len(v) == sum(len(n.points) for n in g.nodes if n.points is not None)
    colours = cluster_colours([n.id for n in g.nodes])
    first = next(n for n in g.nodes if n.points is not None)
    rows = np.asarray(v["node"]) == first.id
    assert (np.stack([v["red"], v["green"], v["blue"]], axis=1)[rows] == colours[first.id]).all()


def test_png_is_written(tmp_path, merged):
    state, g = merged
    frags = {k: state.fragment(k) for k in state.fragments}
    path = render.write_graph(g, tmp_path / "m.png", "png", fragments=frags, poses=state.poses().poses,
                              sessions={k: f.session for k, f in frags.items()})
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="--format"):
        render.write_graph(g, tmp_path / "m.x", "obj")


def test_footprint_is_the_convex_hull():
    square = np.array([[0, 0], [2, 0], [2, 2], [0, 2], [1, 1], [1, 0]], dtype=float)
    hull = footprint(square)
    assert {tuple(p) for p in hull} == {(0, 0), (2, 0), (2, 2), (0, 2)}
    assert footprint(np.array([[0, 0], [1, 1], [2, 2]], dtype=float)) is None  # collinear
