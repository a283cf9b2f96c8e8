"""ScanNet labelled points importer, joined with a layout and text (fixtures written here)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sgalign_client.fragment import ValidationError
from sgalign_client.io.scannet import NYU40_CLASSES, load_scannet_layout, load_scannet_points, nyu40_name
from sgalign_client.io.scannet_text import load_scannet_text


def write_points(path, seed=0):
    """Three objects (ids 0, 1, 4) plus unlabelled points (-1); object 4 has only 2 points."""
    rng = np.random.default_rng(seed)
    ids = np.array([-1] * 5 + [0] * 30 + [1] * 20 + [4] * 2, dtype=np.int32)
    rng.shuffle(ids)
    xyz = rng.normal(size=(ids.size, 3)).astype(np.float32) + ids[:, None].astype(np.float32)
    rgb = rng.integers(0, 256, size=(ids.size, 3), dtype=np.uint8)
    nyu40 = np.where(ids == 0, 5, np.where(ids == 1, 7, 0)).astype(np.uint8)
    np.savez(path, xyz=xyz, rgb=rgb, object_id=ids, nyu40=nyu40)
    return xyz, rgb, ids


def write_layout(path):
    path.write_text(json.dumps({"scene": "scene0009_00", "scene_type": "Office", "objects": [
        {"id": 0, "label": "office chair", "bbox_center": [0, 0, 0.5], "bbox_size": [0.5, 0.5, 1.0], "rgb": [10, 20, 30]},
        {"id": 9, "label": "not in the points", "bbox_center": [3, 3, 3], "bbox_size": [1, 1, 1]},
    ]}))
    return path


def test_points_only(tmp_path):
    xyz, rgb, ids = write_points(tmp_path / "scene0009_00.npz")
    frag = load_scannet_points(tmp_path / "scene0009_00.npz")
    assert frag.node_ids == ["0", "1", "4"]
    assert frag.attributes["scan_id"] == "scene0009_00" and frag.attributes["box_source"] == "points"
    n0 = frag.node("0")
    assert n0.points.dtype == np.float32 and n0.colors.dtype == np.uint8
    np.testing.assert_array_equal(n0.points, xyz[ids == 0])  # file order kept
    np.testing.assert_array_equal(n0.colors, rgb[ids == 0])  # real camera colour
    np.testing.assert_allclose(n0.box.center, (xyz[ids == 0].min(0) + xyz[ids == 0].max(0)) / 2, rtol=1e-6)
    assert n0.label == "chair" and n0.attributes["nyu40"] == "5"
    assert frag.node("1").label == "table"
    assert frag.modalities == {"P", "S"}


def test_min_points_drops_and_counts(tmp_path):
    write_points(tmp_path / "s.npz")
    frag = load_scannet_points(tmp_path / "s.npz", min_points=3)
    assert frag.node_ids == ["0", "1"] and frag.attributes["dropped_small_objects"] == "1"


def test_joined_with_layout_and_text(tmp_path):
    write_points(tmp_path / "s.npz")
    layout = write_layout(tmp_path / "scene0009_00.json")
    refer = tmp_path / "refer.json"
    refer.write_text(json.dumps([{"scene_id": "scene0009_00", "object_id": "0", "ann_id": "0", "description": "a black chair."},
                                 {"scene_id": "scene0009_00", "object_id": "0", "ann_id": "1", "description": "the chair by the desk."}]))
    frag = load_scannet_points(tmp_path / "s.npz", layout, load_scannet_text(refer))
    assert frag.attributes["scan_id"] == "scene0009_00" and frag.attributes["box_source"] == "layout"
    n0 = frag.node("0")
    assert n0.label == "office chair" and n0.attributes["rgb"] == "10,20,30"
    np.testing.assert_array_equal(n0.box.size, [0.5, 0.5, 1.0])
    assert n0.caption == "a black chair." and n0.referrals == ("the chair by the desk.",)
    assert frag.node("1").label == "table" and frag.node("1").caption is None  # not in layout: from points
    assert "9" not in frag.node_ids  # a layout object without points is not a points node
    assert frag.modalities == {"P", "S", "T", "R"}
    # an already loaded layout fragment works the same
    assert load_scannet_points(tmp_path / "s.npz", load_scannet_layout(layout)).node("0") == \
        load_scannet_points(tmp_path / "s.npz", layout).node("0")


def test_bad_npz_names_the_field(tmp_path):
    np.savez(tmp_path / "bad.npz", xyz=np.zeros((4, 3), np.float32), rgb=np.zeros((4, 3), np.uint8),
             object_id=np.zeros(3, np.int32), nyu40=np.zeros(4, np.uint8))
    with pytest.raises(ValidationError, match="object_id"):
        load_scannet_points(tmp_path / "bad.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(ValidationError, match="missing arrays"):
        load_scannet_points(tmp_path / "other.npz")


def test_nyu40_names():
    assert len(NYU40_CLASSES) == 41 and nyu40_name(33) == "toilet" and nyu40_name(200) == "nyu40:200"


def test_max_points_subsamples_deterministically(tmp_path):
    xyz, _, ids = write_points(tmp_path / "s.npz")
    a = load_scannet_points(tmp_path / "s.npz", max_points=10)
    b = load_scannet_points(tmp_path / "s.npz", max_points=10)
    n0 = a.node("0")
    assert n0.points.shape == (10, 3) and n0.colors.shape == (10, 3) and n0.attributes["points_total"] == "30"
    assert n0 == b.node("0")  # seeded: the same points every time
    assert {tuple(p) for p in n0.points} <= {tuple(p) for p in xyz[ids == 0]}
    np.testing.assert_allclose(n0.box.size, xyz[ids == 0].max(0) - xyz[ids == 0].min(0), rtol=1e-6)  # box of all points
    assert a.node("1").points.shape == (10, 3)
    assert "points_total" not in a.node("4").attributes and a.node("4").points.shape == (2, 3)  # kept whole
