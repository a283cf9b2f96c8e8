"""ScanRefer / Nr3D text index: order, the caption-vs-referral rule, joining a fragment."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from sgalign_client.fragment import Box, Fragment, Node, ValidationError
from sgalign_client.io.scannet_text import attach_text, load_scannet_text


def write_scanrefer(path, rows):
    path.write_text(json.dumps([
        {"scene_id": s, "object_id": str(o), "object_name": "chair", "ann_id": str(a), "description": d, "token": []}
        for s, o, a, d in rows
    ]))
    return path


def write_nr3d(path, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["stimulus_id", "utterance", "scan_id", "instance_type", "target_id"])
        for i, (s, o, u) in enumerate(rows):
            w.writerow([f"{s}-chair-{i}", u, s, "chair", o])
    return path


@pytest.fixture
def text_files(tmp_path):
    refer = write_scanrefer(tmp_path / "refer.json", [
        ("scene0001_00", 3, 2, "the second  description."),
        ("scene0001_00", 3, 0, "a brown chair. it is by the table."),
        ("scene0001_00", 3, 10, "tenth, after the second numerically"),
        ("scene0002_00", 1, 0, "a lamp in another scan"),
    ])
    nr3d = write_nr3d(tmp_path / "nr3d.csv", [
        ("scene0001_00", 3, "The chair closest to the door."),
        ("scene0001_00", 5, "The smaller table."),
        ("scene0001_00", 3, "Facing the bed, the chair on the left."),
    ])
    return refer, nr3d


def test_order_and_caption_rule(text_files):
    text = load_scannet_text(*text_files)
    assert len(text) == 7
    assert text.scans == ["scene0001_00", "scene0002_00"]
    assert text.objects("scene0001_00") == ["3", "5"]
    sents = text.for_object("scene0001_00", 3)
    assert [s.source for s in sents] == ["scanrefer"] * 3 + ["nr3d"] * 2
    assert [s.ann_id for s in sents[:3]] == ["0", "2", "10"]  # numeric, not lexical, ann_id order
    caption, referrals = text.caption_and_referrals("scene0001_00", "3")
    assert caption == "a brown chair. it is by the table."
    assert referrals == ("the second description.", "tenth, after the second numerically",
                         "The chair closest to the door.", "Facing the bed, the chair on the left.")
    # Nr3D only: referrals, no caption
    assert text.caption_and_referrals("scene0001_00", 5) == (None, ("The smaller table.",))
    assert text.caption_and_referrals("scene0001_00", 99) == (None, ())


def test_either_source_alone(text_files):
    refer, nr3d = text_files
    assert len(load_scannet_text(scanrefer_json=refer)) == 4
    assert len(load_scannet_text(nr3d_csv=nr3d)) == 3
    assert len(load_scannet_text()) == 0


def test_attach_text_joins_by_node_id(text_files):
    text = load_scannet_text(*text_files)
    box = Box(center=np.zeros(3), size=np.ones(3))
    frag = Fragment(nodes=(Node(id="3", box=box), Node(id="5", box=box), Node(id="7", box=box, caption="kept")),
                    attributes={"scan_id": "scene0001_00"})
    out = attach_text(frag, text)
    assert out.node("3").caption.startswith("a brown chair") and len(out.node("3").referrals) == 4
    assert out.node("5").caption is None and out.node("5").referrals == ("The smaller table.",)
    assert out.node("7").caption == "kept"
    assert out.attributes["text_sources"] == "scanrefer,nr3d"
    with pytest.raises(ValidationError, match="scan_id"):
        attach_text(frag.replace(attributes={}), text)


def test_bad_files_name_the_problem(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"not": "a list"}')
    with pytest.raises(ValidationError, match="ScanRefer"):
        load_scannet_text(scanrefer_json=bad)
    csv_bad = tmp_path / "bad.csv"
    csv_bad.write_text("a,b\n1,2\n")
    with pytest.raises(ValidationError, match="missing columns"):
        load_scannet_text(nr3d_csv=csv_bad)
