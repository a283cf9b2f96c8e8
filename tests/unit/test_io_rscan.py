"""3RScan structured-array points: layout, no label colours as appearance, joins with 3DSSG and the class CSV."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sgalign_client.fragment import ValidationError
from sgalign_client.io.rscan import RSCAN_DTYPE, default_scan_id, load_3rscan_points, read_class_mapping

SCAN = "0cac7578-8d6f-2d13-8c2d-bfa7a04f8af3"


def make_points(seed=0):
    """objectId 0 (unlabelled) x4, 3 (chair, globalId 10) x12, 5 (table, globalId 20) x8, 6 x1."""
    rng = np.random.default_rng(seed)
    oid = np.array([0] * 4 + [3] * 12 + [5] * 8 + [6], dtype=np.int16)
    rng.shuffle(oid)
    arr = np.zeros(oid.size, dtype=RSCAN_DTYPE)
    xyz = rng.normal(size=(oid.size, 3)).astype(np.float32)
    arr["x"], arr["y"], arr["z"] = xyz.T
    arr["objectId"] = oid
    arr["globalId"] = np.select([oid == 3, oid == 5, oid == 6], [10, 20, 30], 0)
    arr["NYU40"] = np.select([oid == 3, oid == 5], [5, 7], 40)
    arr["Eigen13"], arr["RIO27"] = 4, 7
    palette = {0: (0, 0, 0), 3: (255, 0, 0), 5: (0, 255, 0), 6: (0, 0, 255)}  # per-class label colours
    for k, (r, g, b) in palette.items():
        arr["red"][oid == k], arr["green"][oid == k], arr["blue"][oid == k] = r, g, b
    return arr, xyz


def write_mapping(path):
    path.write_text('"The following gives a full list of the classes,\nwith mappings.",,,,\n'
                    "Global ID,Label,,NYU40 Mapping,\n10,office chair,5,chair\n20,coffee table,7,table\n")
    return path


def write_relationships(path):
    path.write_text(json.dumps({"scans": [
        {"scan": SCAN, "split": 1, "objects": {"3": "chair", "5": "table", "6": "lamp", "9": "wall"},
         "relationships": [[3, 5, 2, "left"], [3, 9, 14, "attached to"], [5, 3, 3, "right"]]},
        {"scan": SCAN, "split": 2, "objects": {"3": "chair", "5": "table"},
         "relationships": [[3, 5, 2, "left"], [6, 5, 15, "standing on"]]},
        {"scan": "other", "split": 1, "objects": {"3": "bed"}, "relationships": []},
    ]}))
    return path


def test_points_file_layout(tmp_path):
    arr, xyz = make_points()
    folder = tmp_path / SCAN
    folder.mkdir()
    np.save(folder / "data.npy", arr)
    frag = load_3rscan_points(folder / "data.npy")
    assert frag.attributes["scan_id"] == SCAN == default_scan_id(folder / "data.npy")
    assert frag.node_ids == ["3", "5", "6"]  # objectId 0 is unlabelled
    chair = frag.node("3")
    np.testing.assert_array_equal(chair.points, xyz[arr["objectId"] == 3])
    assert chair.points.dtype == np.float32
    assert all(n.colors is None for n in frag.nodes)  # label colours never become appearance
    assert chair.label == "chair" and chair.attributes == {"global_id": "10", "nyu40": "5", "eigen13": "4", "rio27": "7"}
    assert frag.edges == () and frag.modalities == {"P", "S"}


def test_joins_class_names_and_relationships(tmp_path):
    arr, _ = make_points()
    rels, mapping = write_relationships(tmp_path / "rel.json"), write_mapping(tmp_path / "map.csv")
    frag = load_3rscan_points(arr, rels, scan_id=SCAN, class_mapping_csv=mapping)
    assert frag.node("3").label == "office chair" and frag.node("5").label == "coffee table"
    assert frag.node("6").label == "lamp"  # globalId 30 not in the CSV: the 3DSSG label
    assert [(e.source, e.target, e.relation) for e in frag.edges] == [
        ("3", "5", "left"), ("5", "3", "right"), ("6", "5", "standing on")]  # union of splits, deduplicated
    assert frag.attributes["dropped_edges"] == "1"  # 3 -> 9: wall has no points
    one = load_3rscan_points(arr, rels, scan_id=SCAN, split=1)
    assert len(one.edges) == 2 and one.attributes["split"] == "1"
    with pytest.raises(ValidationError, match="no 3DSSG graph"):
        load_3rscan_points(arr, rels, scan_id="missing")
    with pytest.raises(ValidationError, match="scan_id"):
        load_3rscan_points(arr, rels)


def test_min_points_and_bad_input(tmp_path):
    arr, _ = make_points()
    frag = load_3rscan_points(arr, min_points=2)
    assert frag.node_ids == ["3", "5"] and frag.attributes["dropped_small_objects"] == "1"
    with pytest.raises(ValidationError, match="missing fields"):
        load_3rscan_points(np.zeros(3, dtype=[("x", "<f4")]))
    with pytest.raises(ValidationError, match="no fields"):
        load_3rscan_points(np.zeros((3, 3), np.float32))


def test_class_mapping_reader(tmp_path):
    assert read_class_mapping(write_mapping(tmp_path / "m.csv")) == {10: "office chair", 20: "coffee table"}
    (tmp_path / "bad.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ValidationError, match="Global ID"):
        read_class_mapping(tmp_path / "bad.csv")


def test_max_points():
    arr, _ = make_points()
    frag = load_3rscan_points(arr, max_points=5)
    assert frag.node("3").points.shape == (5, 3) and frag.node("3").attributes["points_total"] == "12"
    assert frag.node("6").points.shape == (1, 3)
