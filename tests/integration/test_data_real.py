"""The protocol, derivers and predicted mode on the real ScanNet layouts, points and text."""

from __future__ import annotations

import numpy as np
import pytest

from sgalign_client import geometry
from sgalign_client.io.scannet import load_scannet_layout, load_scannet_points
from sgalign_client.io.scannet_text import load_scannet_text
from sgalign_server.data.derive import attach_real_text
from sgalign_server.data.pairs_dir import load_pairs_dir, write_pairs_dir
from sgalign_server.data.predicted import make_predicted_pairs, match_boxes_iou, write_perturbed_layouts
from sgalign_server.data.protocol import make_pairs
from shared_data import data_path


@pytest.fixture(scope="module")
def layouts():
    folder = data_path("scannet-layouts", "train")
    return [load_scannet_layout(p) for p in sorted(folder.glob("*.json"))[:40]]


@pytest.fixture(scope="module")
def points_scan():
    npz = data_path("scannet-scene0000", "scene0000_00.npz")
    layout = data_path("scannet-layouts", "train", "scene0000_00.json")
    return load_scannet_points(npz, layout=layout)


def test_layout_pairs_protocol(layouts):
    pairs = make_pairs(layouts, 30, seed=0, derive="SRT")
    assert len(pairs) == 60
    for p in pairs[:30]:
        assert 0.1 <= p.meta["overlap"] <= 0.9
        shared = sorted(set(p.source.node_ids) & set(p.reference.node_ids))
        assert [s for s, _ in p.correspondences] == shared
        assert p.derived == {"R", "S", "T"} and p.source.edges
        scan = next(s for s in layouts if s.attributes["scan_id"] == p.scan_id)
        for s, _ in p.correspondences:
            a, b, orig = p.source.node(s).box, p.reference.node(s).box, scan.node(s).box
            if np.allclose(a.size, orig.size) and np.allclose(b.size, orig.size):
                np.testing.assert_allclose(geometry.apply(p.T_ref_from_src, a.center[None])[0], b.center, atol=1e-6)
    for p in pairs[30:]:
        a, b = p.scan_id.split("|")
        assert a != b and not p.correspondences


def test_point_scan_pairs_crop_points(points_scan):
    pairs = make_pairs([points_scan], 10, seed=1, negatives=False, noise=0.005)
    for p in pairs:
        assert 0.1 <= p.meta["overlap"] <= 0.9
        for n in p.source.nodes:
            assert len(n.points) >= 50
            assert len(n.points) <= len(points_scan.node(n.id).points)
        assert any(len(n.points) < len(points_scan.node(n.id).points) for n in p.source.nodes)  # some objects cut


def test_real_text_attaches_to_sub_scans(points_scan):
    text = load_scannet_text(data_path("scannet-text", "ScanRefer_filtered_train_sampled1000.json"),
                             data_path("scannet-text", "nr3d_train_sampled1000.csv"))
    scans = [s for s in text.scans if s.startswith("scene0000_00")]
    if not scans:
        pytest.skip("the sampled text has no sentence for scene0000_00")
    with_text = attach_real_text(points_scan, text)
    assert with_text.attributes["real_text"] in ("R", "R,T", "T")
    pairs = make_pairs([points_scan], 3, seed=2, negatives=False, text=text)
    assert any(n.referrals or n.caption for p in pairs for n in p.source.nodes)


def test_predicted_mode_on_perturbed_real_layouts(tmp_path, layouts):
    src = data_path("scannet-layouts", "train")
    written = write_perturbed_layouts(src, tmp_path / "pred", seed=0, limit=10)
    preds = [load_scannet_layout(p) for p in written]
    gts = layouts[:10]
    m = match_boxes_iou(gts[0], preds[0])
    assert 0.6 * len(gts[0].nodes) <= len(m) <= len(gts[0].nodes)
    pairs = make_predicted_pairs(gts, preds, 10, seed=0)
    assert len(pairs) == 20 and all(p.correspondences for p in pairs[:10])
    write_pairs_dir(pairs[:4], tmp_path / "pairs")
    assert [p.correspondences for p in load_pairs_dir(tmp_path / "pairs")] == [p.correspondences for p in pairs[:4]]
