"""Format detection by extension and content, dispatch, and `sgalign convert` on fixtures."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from sgalign_client.cli import main
from sgalign_client.fragment import Box, Fragment, Node, ValidationError
from sgalign_client.io.fragment_file import read_fragment, write_fragment
from sgalign_client.io.registry import FORMATS, detect_format, detect_kind, load_fragment, load_inputs
from sgalign_client.io.rscan import RSCAN_DTYPE


@pytest.fixture
def files(tmp_path):
    ids = np.array([0] * 5 + [1] * 4 + [-1] * 2, np.int32)
    xyz = np.random.default_rng(0).normal(size=(ids.size, 3)).astype(np.float32)
    np.savez(tmp_path / "scene0005_00.npz", xyz=xyz, rgb=np.full((ids.size, 3), 7, np.uint8), object_id=ids,
             nyu40=np.full(ids.size, 5, np.uint8))
    (tmp_path / "layout.json").write_text(json.dumps({"scene": "scene0005_00", "objects": [
        {"id": 0, "label": "chair", "bbox_center": [0, 0, 0], "bbox_size": [1, 1, 1]}]}))
    (tmp_path / "refer.json").write_text(json.dumps([
        {"scene_id": "scene0005_00", "object_id": "1", "ann_id": "0", "description": "a chair by the wall."}]))
    with open(tmp_path / "nr3d.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["stimulus_id", "utterance", "scan_id", "target_id"])
        w.writerow(["x", "the chair near the door", "scene0005_00", "0"])
    (tmp_path / "rel.json").write_text(json.dumps({"scans": [
        {"scan": "s1", "split": 1, "objects": {"1": "floor", "2": "bed"}, "relationships": [[2, 1, 15, "standing on"]]},
        {"scan": "s2", "split": 1, "objects": {"4": "sofa"}, "relationships": []}]}))
    (tmp_path / "map.csv").write_text("preamble,,\nGlobal ID,Label,\n1,floor,\n2,bed,\n")
    arr = np.zeros(6, RSCAN_DTYPE)
    arr["x"] = np.arange(6)
    arr["objectId"] = [1, 1, 1, 2, 2, 0]
    arr["globalId"] = [1, 1, 1, 2, 2, 0]
    (tmp_path / "s1").mkdir()
    np.save(tmp_path / "s1" / "data.npy", arr)
    (tmp_path / "dsg.json").write_text(json.dumps({"directed": False, "edges": [], "layer_ids": [2, 3, 4, 5],
                                                   "mesh_layer_id": 1, "multigraph": False, "nodes": []}))
    write_fragment(Fragment(nodes=(Node(id="a", box=Box(center=np.zeros(3), size=np.ones(3))),)), tmp_path / "frag.json")
    return tmp_path


def test_detect(files):
    assert detect_format(files / "scene0005_00.npz") == "scannet-points"
    assert detect_format(files / "layout.json") == "scannet-layouts"
    assert detect_format(files / "rel.json") == "3dssg"
    assert detect_format(files / "s1" / "data.npy") == "3rscan"
    assert detect_format(files / "dsg.json") == "spark-dsg"
    assert detect_format(files / "frag.json") == "fragment"
    assert detect_kind(files / "refer.json") == "scanrefer" and detect_kind(files / "nr3d.csv") == "nr3d"
    assert detect_kind(files / "map.csv") == "3rscan-class-mapping"
    with pytest.raises(ValidationError, match="no scene graph on its own"):
        detect_format(files / "nr3d.csv")
    (files / "x.txt").write_text("hi")
    with pytest.raises(ValidationError, match="unknown file type"):
        detect_format(files / "x.txt")
    (files / "odd.json").write_text('{"hello": 1}')
    with pytest.raises(ValidationError, match="unknown JSON content"):
        detect_format(files / "odd.json")
    with pytest.raises(FileNotFoundError):
        detect_format(files / "absent.json")


def test_load_fragment_dispatch(files):
    assert load_fragment(files / "layout.json").node_ids == ["0"]
    assert load_fragment(files / "scene0005_00.npz").node_ids == ["0", "1"]
    assert load_fragment(files / "rel.json").attributes["scan_id"] == "s1"  # the first scan
    assert load_fragment(files / "rel.json", scan="s2").node_ids == ["4"]
    assert load_fragment(files / "rel.json", scan="s1", split=1).attributes["split"] == "1"
    assert load_fragment(files / "s1" / "data.npy").node_ids == ["1", "2"]
    assert load_fragment(files / "frag.json") == read_fragment(files / "frag.json")
    with pytest.raises(ValidationError, match="unknown format"):
        load_fragment(files / "layout.json", "ply")
    assert set(FORMATS) == {"scannet-layouts", "scannet-points", "3rscan", "3dssg", "spark-dsg", "fragment"}


def test_load_inputs_tells_companions_apart(files):
    frag = load_inputs("scannet-points", [files / "nr3d.csv", files / "scene0005_00.npz", files / "refer.json",
                                          files / "layout.json"], map_id="m", session="s", key="k")
    assert (frag.map_id, frag.session, frag.key) == ("m", "s", "k")
    assert frag.node("0").label == "chair" and frag.node("0").referrals == ("the chair near the door",)
    assert frag.node("1").caption == "a chair by the wall."
    rs = load_inputs("3rscan", [files / "s1" / "data.npy", files / "rel.json", files / "map.csv"])
    assert rs.node("2").label == "bed" and [(e.source, e.target) for e in rs.edges] == [("2", "1")]
    with pytest.raises(ValidationError, match="second scanrefer"):
        load_inputs("scannet-points", [files / "scene0005_00.npz", files / "refer.json", files / "refer.json"])
    with pytest.raises(ValidationError, match="needs a scannet-points file"):
        load_inputs("scannet-points", [files / "layout.json"])
    with pytest.raises(ValidationError, match="split: applies to 3dssg and 3rscan"):
        load_inputs("scannet-layouts", [files / "layout.json"], split="1")
    with pytest.raises(ValidationError, match="takes one input file"):
        load_inputs("3dssg", [files / "rel.json", files / "rel.json"])


def test_convert_cli(files, capsys):
    out = files / "out.json"
    assert main(["convert", "--from", "3dssg", str(files / "rel.json"), "--scan", "s1", "--out", str(out),
                 "--map", "house", "--key", "k1"]) == 0
    line = capsys.readouterr().out.strip()
    assert line == f"wrote {out}: 2 nodes, 1 edges, modalities T (derived: T)"
    frag = read_fragment(out)
    assert frag.map_id == "house" and frag.key == "k1" and frag == load_inputs("3dssg", [files / "rel.json"], map_id="house", key="k1")
    # errors are one readable line and exit status 2
    assert main(["convert", "--from", "3dssg", str(files / "rel.json"), "--scan", "nope", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("sgalign convert: error: ") and "no 3DSSG graph for scan 'nope'" in err and "\n" not in err
