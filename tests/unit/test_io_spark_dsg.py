"""spark_dsg / Hydra DSG: the old (v1.0.0) JSON layout written here, the package and the plain-JSON
reader agreeing, and export -> DynamicSceneGraph.load -> import round trips."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sgalign_client.fragment import Box, Edge, Fragment, Node, ValidationError
from sgalign_client.io.spark_dsg import export_spark_dsg, load_spark_dsg, symbol_str

spark_dsg = pytest.importorskip("spark_dsg")

IDENTITY = {"w": 1.0, "x": 0.0, "y": 0.0, "z": 0.0}


def sym(char: str, index: int) -> int:
    return (ord(char) << 56) | index


def old_object(index, lo, hi, label, color):
    centre = [(a + b) / 2 for a, b in zip(lo, hi)]
    return {"id": sym("O", index), "layer": 2, "attributes": {
        "bounding_box": {"max": hi, "min": lo, "type": "AABB", "world_P_center": centre, "world_R_center": IDENTITY},
        "color": color, "is_active": True, "last_update_time_ns": 1, "mesh_connections": [], "name": f"O({index})",
        "position": centre, "registered": True, "semantic_label": label, "type": "ObjectNodeAttributes",
        "world_R_object": IDENTITY}}


def old_plain(char, index, layer, type_name):
    attrs = {"bounding_box": {"max": [0.0] * 3, "min": [0.0] * 3, "type": "INVALID", "world_P_center": [0.0] * 3,
                              "world_R_center": IDENTITY},
             "color": [0, 0, 0], "is_active": False, "last_update_time_ns": 0, "name": f"{char}({index})",
             "position": [1.0, 1.0, 1.0], "semantic_label": 0, "type": type_name}
    if type_name == "PlaceNodeAttributes":
        attrs.update({"deformation_connections": [], "distance": 0.5, "mesh_vertex_labels": [], "num_basis_points": 0,
                      "pcl_mesh_connections": [], "voxblox_mesh_connections": []})
    return {"id": sym(char, index), "layer": layer, "attributes": attrs}


def edge(s, t):
    return {"info": {"type": "EdgeAttributes", "weight": 1.0, "weighted": False}, "source": s, "target": t}


@pytest.fixture
def old_layout_file(tmp_path):
    """A Hydra v1.0.0 graph: objects O(0), O(1) (edge between them), O(2) alone; a place under a room."""
    nodes = [old_object(0, [0.0, 0.0, 0.0], [1.0, 2.0, 1.0], 3, [10, 20, 30]),
             old_object(1, [2.0, 0.0, 0.0], [2.5, 0.5, 0.5], 7, [40, 50, 60]),
             old_object(2, [5.0, 5.0, 0.0], [6.0, 6.0, 2.0], 3, [70, 80, 90]),
             old_plain("p", 0, 3, "PlaceNodeAttributes"), old_plain("R", 0, 4, "RoomNodeAttributes")]
    edges = [edge(sym("O", 0), sym("O", 1)), edge(sym("p", 0), sym("O", 0)), edge(sym("R", 0), sym("p", 0))]
    path = tmp_path / "hydra_old.json"
    path.write_text(json.dumps({"directed": False, "edges": edges, "layer_ids": [2, 3, 4, 5], "mesh_edges": [],
                                "mesh_layer_id": 1, "multigraph": False, "nodes": nodes}))
    return path


@pytest.mark.parametrize("use_package", [True, False])
def test_old_layout(old_layout_file, use_package):
    frag = load_spark_dsg(old_layout_file, use_package=use_package, label_names={3: "chair"})
    assert frag.attributes["reader"] == ("spark_dsg" if use_package else "json")
    assert frag.node_ids == ["O(0)", "O(1)", "O(2)"]
    o0 = frag.node("O(0)")
    np.testing.assert_allclose(o0.box.center, [0.5, 1.0, 0.5])
    np.testing.assert_allclose(o0.box.size, [1.0, 2.0, 1.0])
    assert o0.label == "chair" and frag.node("O(1)").label == "7"
    assert o0.attributes["rgb"] == "10,20,30" and o0.attributes["semantic_label"] == "3"
    assert o0.attributes["room"] == "R(0)" and "room" not in frag.node("O(1)").attributes
    assert frag.edges == (Edge("O(0)", "O(1)", "connected to"),)
    assert (frag.attributes["places"], frag.attributes["rooms"], frag.attributes["agents"]) == ("1", "1", "0")
    assert frag.modalities == {"S"}


def test_both_readers_agree_on_current_layout(old_layout_file, tmp_path):
    """Re-save with the package (current layout, SPARK_DSG_header) and read it both ways."""
    g = spark_dsg.DynamicSceneGraph.load(str(old_layout_file))
    g.save(str(tmp_path / "current.json"), include_mesh=False)
    assert "SPARK_DSG_header" in json.loads((tmp_path / "current.json").read_text())
    by_package = load_spark_dsg(tmp_path / "current.json", use_package=True)
    by_json = load_spark_dsg(tmp_path / "current.json", use_package=False)
    old = load_spark_dsg(old_layout_file)
    strip = {"attributes": {}}
    assert by_package.replace(**strip) == by_json.replace(**strip) == old.replace(**strip)


def fragment_to_export():
    box = lambda c, s, yaw=0.0: Box(center=np.array(c, float), size=np.array(s, float), yaw=yaw)  # noqa: E731
    pts = np.array([[3.0, 3.0, 0.0], [3.5, 3.2, 0.4], [3.1, 3.9, 0.2]], np.float32)
    nodes = (Node(id="12", box=box([1, 2, 0.5], [1, 1, 1], 0.3), label="chair", caption="a red chair",
                  referrals=("the chair by the table",), attributes={"rgb": "200,10,10"}),
             Node(id="table_1", box=box([0, 0, 0.4], [2, 1, 0.8]), label="table"),
             Node(id="p", points=pts, colors=np.full((3, 3), 100, np.uint8)),  # no box: from the points
             Node(id="3", box=box([4, 4, 1], [0.2, 0.2, 2]), label="chair"))
    edges = (Edge("12", "table_1", "left of"), Edge("table_1", "12", "right of"), Edge("12", "table_1", "close by"),
             Edge("3", "12", "near"))
    return Fragment(nodes=nodes, edges=edges, map_id="m", session="s1", key="k", frame="odom",
                    attributes={"scan_id": "x"})


def test_export_round_trip(tmp_path):
    frag = fragment_to_export()
    out = export_spark_dsg(frag, tmp_path / "out.json")
    g = spark_dsg.DynamicSceneGraph.load(str(out))  # the package reads what we wrote
    objects = g.get_layer(spark_dsg.DsgLayers.OBJECTS)
    assert objects.num_nodes() == 4 and objects.num_edges() == 2  # undirected, one per node pair
    assert g.get_labelspace(2, 0).labels_to_names == {0: "chair", 1: "table"}
    np.testing.assert_allclose(g.get_node(spark_dsg.NodeSymbol("O", 0)).attributes.position, [1, 2, 0.5])
    for use_package in (True, False):
        back = load_spark_dsg(out, use_package=use_package)
        assert back.node_ids == frag.node_ids
        assert [(e.source, e.target, e.relation) for e in back.edges] == [
            (e.source, e.target, e.relation) for e in frag.edges]
        assert (back.map_id, back.session, back.key, back.frame, dict(back.attributes)) == ("m", "s1", "k", "odom", {"scan_id": "x"})
        for a, b in zip(frag.nodes, back.nodes):
            ref_box = a.box if a.box is not None else Box.from_points(a.points)
            np.testing.assert_allclose(b.box.center, ref_box.center, atol=1e-6)
            np.testing.assert_allclose(b.box.size, ref_box.size, atol=1e-6)
            assert math.isclose(b.box.yaw, ref_box.yaw, abs_tol=1e-6)
            assert (b.label, b.caption, b.referrals, dict(b.attributes)) == (a.label, a.caption, a.referrals, dict(a.attributes))
            assert b.points is None  # point clouds are not exported


def test_export_refuses_nodes_without_position(tmp_path):
    frag = Fragment(nodes=(Node(id="t", caption="a toilet"),))
    with pytest.raises(ValidationError, match='nodes\\["t"\\]: has no position'):
        export_spark_dsg(frag, tmp_path / "x.json")
    with pytest.raises(ValidationError, match=".json"):
        export_spark_dsg(fragment_to_export(), tmp_path / "x.sparkdsg")


def test_not_a_scene_graph(tmp_path):
    (tmp_path / "x.json").write_text('{"a": 1}')
    with pytest.raises(ValidationError, match="nodes"):
        load_spark_dsg(tmp_path / "x.json", use_package=False)
    with pytest.raises(ValidationError, match="spark_dsg cannot read it"):
        load_spark_dsg(tmp_path / "x.json", use_package=True)
    assert symbol_str(sym("O", 12)) == "O(12)"


@pytest.mark.parametrize("use_package", [True, False])
def test_object_directly_under_a_room(tmp_path, use_package):
    nodes = [old_object(0, [0.0, 0.0, 0.0], [1.0, 1.0, 1.0], 1, [1, 2, 3]), old_plain("R", 4, 4, "RoomNodeAttributes")]
    path = tmp_path / "g.json"
    path.write_text(json.dumps({"directed": False, "edges": [edge(sym("R", 4), sym("O", 0))], "layer_ids": [2, 3, 4, 5],
                                "mesh_edges": [], "mesh_layer_id": 1, "multigraph": False, "nodes": nodes}))
    assert load_spark_dsg(path, use_package=use_package).node("O(0)").attributes["room"] == "R(4)"


def test_bad_edge_names_it(tmp_path):
    path = tmp_path / "g.json"
    path.write_text(json.dumps({"layer_ids": [2], "nodes": [], "edges": [{"source": 1}]}))
    with pytest.raises(ValidationError, match=r"edges\[0\]: bad edge"):
        load_spark_dsg(path, use_package=False)
