"""Predicted-vs-ground-truth mode: box IoU, Hungarian matching, perturbed layouts, pairs."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sgalign_client import geometry
from sgalign_client.fragment import Box, Fragment, Node
from sgalign_client.io.scannet import load_scannet_layout
from sgalign_server.data.predicted import (box_iou, layout_json, make_predicted_pairs, match_boxes_iou, perturb_layout,
                                           write_perturbed_layouts)


def boxes(*specs, scan="s") -> Fragment:
    return Fragment(nodes=tuple(Node(id=i, box=Box(center=c, size=s, yaw=y), label="x") for i, c, s, y in specs),
                    attributes={"scan_id": scan})


def test_box_iou_hand_computed():
    a = Box(center=(0, 0, 0), size=(1, 1, 1))
    assert box_iou(a, a) == pytest.approx(1.0)
    assert box_iou(a, Box(center=(0.5, 0, 0), size=(1, 1, 1))) == pytest.approx(0.5 / 1.5)
    assert box_iou(a, Box(center=(0, 0, 0.5), size=(1, 1, 1))) == pytest.approx(0.5 / 1.5)
    octagon = 2 * (math.sqrt(2) - 1)  # a unit square and itself turned by 45 degrees
    assert box_iou(a, Box(center=(0, 0, 0), size=(1, 1, 1), yaw=math.pi / 4)) == pytest.approx(octagon / (2 - octagon))
    assert box_iou(a, Box(center=(3, 0, 0), size=(1, 1, 1))) == 0.0
    assert box_iou(a, Box(center=(0, 0, 0), size=(0.5, 0.5, 0.5))) == pytest.approx(0.125)


def test_hungarian_beats_greedy_and_threshold_applies():
    gt = boxes(("A", (0.5, 0, 0), (1, 1, 1), 0.0), ("B", (1.5, 0, 0), (1, 1, 1), 0.0), ("C", (9, 9, 0), (1, 1, 1), 0.0))
    # X overlaps A (0.379) and B (0.290); Y overlaps only A (0.9). Greedy would give X-A and leave Y out.
    pred = boxes(("X", (0.95, 0, 0), (1, 1, 1), 0.0), ("Y", (0.45, 0, 0), (0.9, 1, 1), 0.0),
                 ("Z", (9.8, 9, 0), (1, 1, 1), 0.0))  # Z overlaps C with IoU 0.2/1.8 < 0.25
    assert match_boxes_iou(gt, pred) == [("A", "Y"), ("B", "X")]
    assert match_boxes_iou(gt, pred, min_iou=0.3) == [("A", "Y")]
    assert match_boxes_iou(gt, pred, min_iou=0.1) == [("A", "Y"), ("B", "X"), ("C", "Z")]


def grid(scan: str, n: int = 6) -> Fragment:
    return boxes(*[(str(i), (1.2 * (i % n), 1.2 * (i // n), 0.5), (0.8, 0.6, 1.0), 0.0) for i in range(n * n)], scan=scan)


def test_perturb_layout_renumbers_and_keeps_most_objects():
    gt = grid("g")
    pred = perturb_layout(gt, np.random.default_rng(0), p_drop=0.2, p_split=0.1, p_spurious=0.1)
    assert pred.attributes["source"] == "perturbed-ground-truth"
    assert all("score" in n.attributes for n in pred.nodes)
    m = match_boxes_iou(gt, pred)
    assert 0.6 * len(gt.nodes) <= len(m) < len(gt.nodes)
    assert sum(g == p for g, p in m) < len(m)  # ids are fresh, not copied
    assert perturb_layout(gt, np.random.default_rng(0)) == perturb_layout(gt, np.random.default_rng(0))


def test_write_perturbed_layouts_round_trips_through_the_importer(tmp_path):
    src = tmp_path / "gt"
    src.mkdir()
    for k in range(3):
        (src / f"scene000{k}_00.json").write_text(json.dumps(layout_json(grid(f"scene000{k}_00"))))
    written = write_perturbed_layouts(src, tmp_path / "pred", seed=1)
    assert [p.name for p in written] == sorted(p.name for p in src.iterdir())
    again = write_perturbed_layouts(src, tmp_path / "pred2", seed=1)
    assert [p.read_text() for p in written] == [p.read_text() for p in again]
    pred = load_scannet_layout(written[0])
    assert pred.attributes["scan_id"] == "scene0000_00" and all("score" in n.attributes for n in pred.nodes)


def test_predicted_pairs_correspondences_by_iou_and_distractors_kept():
    gts = [grid(f"s{k}") for k in range(3)]
    preds = [perturb_layout(g, np.random.default_rng(k), p_spurious=0.2) for k, g in enumerate(gts)]
    pairs = make_predicted_pairs(gts, preds, 5, seed=0)
    assert len(pairs) == 10
    again = make_predicted_pairs(gts, preds, 5, seed=0)
    assert [p.correspondences for p in pairs] == [p.correspondences for p in again]
    by_id = {p.attributes["scan_id"]: p for p in preds}
    distractors = 0
    for p in pairs[:5]:
        assert p.overlap and 0.1 <= p.meta["overlap"] <= 0.9 and p.correspondences
        pred = by_id[p.scan_id]
        gt = next(g for g in gts if g.attributes["scan_id"] == p.scan_id)
        T_inv = geometry.invert(p.T_ref_from_src)
        for g, r in p.correspondences:
            assert g in p.source.node_ids and r in p.reference.node_ids
            assert box_iou(gt.node(g).box, pred.node(r).box) >= 0.25
            back = geometry.transform_box(T_inv, p.reference.node(r).box)
            assert np.abs(back.center - pred.node(r).box.center).max() < 0.5  # the reference is the predicted layout
        distractors += len(p.reference.nodes) - len(p.correspondences)
    assert distractors > 0
    for p in pairs[5:]:
        assert not p.overlap and not p.correspondences and p.T_ref_from_src is None
    with pytest.raises(ValueError, match="pred_scans"):
        make_predicted_pairs(gts, [grid("other")], 1, seed=0)


def test_iou_matrix_fast_path_equals_exact_clipping():
    from sgalign_server.data.predicted import iou_matrix

    rng = np.random.default_rng(0)
    gt = boxes(*[(f"g{i}", rng.uniform(0, 2, 3), rng.uniform(0.3, 1.0, 3), 0.0) for i in range(8)])
    pred = boxes(*[(f"p{i}", rng.uniform(0, 2, 3), rng.uniform(0.3, 1.0, 3), 0.0 if i % 2 else 0.3) for i in range(8)])
    m = iou_matrix(gt, pred)
    exact = np.array([[box_iou(a.box, b.box) for b in pred.nodes] for a in gt.nodes])
    np.testing.assert_allclose(m, exact, atol=1e-12)
    assert (m > 0).sum() > 8
