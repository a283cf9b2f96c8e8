"""3DSSG relationship graphs: both encodings (JSON and Python-literal strings), selection, edges."""

from __future__ import annotations

import json

import pytest

from sgalign_client.fragment import ValidationError
from sgalign_client.io.dssg import label_caption, load_3dssg, load_3dssg_scan, load_3dssg_scans, load_3dssg_training_graphs


@pytest.fixture
def dssg_file(tmp_path):
    scans = [
        {"scan": "scan-a", "split": 1, "objects": {"1": "floor", "6": "toilet", "7": "armchair"},
         "relationships": [[6, 1, 15, "standing on"], [7, 1, 15, "standing on"], [6, 7, 6, "close by"],
                           [1, 1, 1, "supported by"],  # self-loop, as in the real file
                           [6, 99, 3, "right"],  # unknown object
                           [6, 1, 15, "standing on"]]},  # duplicate
        # the Python-literal-string encoding of some releases
        {"scan": "scan-a", "split": 2, "objects": "{'1': 'floor', '8': 'door'}",
         "relationships": "[(8, 1, 14, 'attached to')]"},
        {"scan": "scan-b", "split": 1, "objects": {"3": "bed"}, "relationships": []},
    ]
    path = tmp_path / "relationships.json"
    path.write_text(json.dumps({"scans": scans}))
    return path


def test_one_fragment_per_split(dssg_file):
    frags = load_3dssg_training_graphs(dssg_file)
    assert [(f.attributes["scan_id"], f.attributes["split"]) for f in frags] == [("scan-a", "1"), ("scan-a", "2"), ("scan-b", "1")]
    a1 = frags[0]
    assert a1.node_ids == ["1", "6", "7"]
    assert a1.node("6").label == "toilet" and a1.node("6").caption == "a toilet"
    assert a1.node("7").caption == "an armchair"
    assert [(e.source, e.target, e.relation) for e in a1.edges] == [("6", "1", "standing on"), ("7", "1", "standing on"), ("6", "7", "close by")]
    assert a1.attributes["dropped_edges"] == "3"  # the self-loop, the unknown endpoint, the duplicate
    assert a1.attributes["derived"] == "T"  # the label captions are declared
    assert a1.modalities == {"T"}
    a2 = frags[1]
    assert a2.node_ids == ["1", "8"] and a2.edges[0].relation == "attached to"


def test_selection_and_whole_scan(dssg_file):
    assert len(load_3dssg(dssg_file, scan="scan-a")) == 2
    assert load_3dssg(dssg_file, scan="scan-a", split=2)[0].node_ids == ["1", "8"]
    with pytest.raises(ValidationError, match="no 3DSSG graph"):
        load_3dssg(dssg_file, scan="nope")
    whole = load_3dssg_scan(dssg_file)  # the first scan, all splits merged
    assert whole.attributes["scan_id"] == "scan-a" and whole.attributes["splits"] == "2"
    assert whole.node_ids == ["1", "6", "7", "8"] and len(whole.edges) == 4
    assert [f.attributes["scan_id"] for f in load_3dssg_scans(dssg_file)] == ["scan-a", "scan-b"]
    assert load_3dssg_scans(dssg_file)[0] == whole


def test_label_captions_off_is_refused(dssg_file):
    with pytest.raises(ValidationError, match="no modality"):
        load_3dssg(dssg_file, label_captions=False)


def test_literal_strings_are_never_evaluated(tmp_path):
    path = tmp_path / "evil.json"
    path.write_text(json.dumps({"scans": [{"scan": "x", "objects": "__import__('os').getcwd()", "relationships": []}]}))
    with pytest.raises(ValidationError, match="not a Python literal"):
        load_3dssg(path)


def test_not_a_3dssg_file(tmp_path):
    path = tmp_path / "x.json"
    path.write_text("[]")
    with pytest.raises(ValidationError, match="scans"):
        load_3dssg(path)


def test_label_caption():
    assert label_caption("trash  can") == "a trash can" and label_caption("Oven") == "an Oven"
