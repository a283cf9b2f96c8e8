"""Predicted-vs-ground-truth mode: the reference comes from a method's predicted layout.

The source sub-scan is cut from the ground-truth layout of a scan, the reference sub-scan from a
second layout of the same scan produced by an instance-segmentation method (the same JSON format
plus a per-object ``score``). Both share the scan's frame before the reference is transformed,
so the ground-truth correspondences are found by 3D box IoU on the whole scans: Hungarian
assignment (``scipy.optimize.linear_sum_assignment``) maximising the summed IoU, pairs with IoU
>= ``min_iou`` (default 0.25) kept. Unmatched predicted objects stay in the reference as
distractors; unmatched ground-truth objects have no partner.

No predicted folder is in shared/data: :func:`perturb_layout` and
:func:`write_perturbed_layouts` make one from ground truth (jittered boxes, dropped and split
objects, label noise, spurious objects) for tests and docs.
"""

from __future__ import annotations

import json
import os
import zlib
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from sgalign_client import geometry
from sgalign_client.fragment import Box, Fragment, Node
from sgalign_server.data import protocol as P
from sgalign_server.data.pairs import ScenePair
from sgalign_server.data.regions import _clip_polygon, box_rectangle, polygon_area


def box_iou(a: Box, b: Box) -> float:
    """3D IoU of two gravity-aligned boxes with yaw: exact footprint intersection x height overlap."""
    dz = min(a.center[2] + a.size[2] / 2, b.center[2] + b.size[2] / 2) - max(a.center[2] - a.size[2] / 2, b.center[2] - b.size[2] / 2)
    if dz <= 0:
        return 0.0
    poly, rect = box_rectangle(a), box_rectangle(b)
    for k in range(4):  # clip a's footprint by each edge of b's (counter-clockwise: inside is left)
        p, q = rect[k], rect[(k + 1) % 4]
        edge = q - p
        normal = np.array([edge[1], -edge[0]])
        poly = _clip_polygon(poly, normal, float(normal @ p))
        if len(poly) == 0:
            return 0.0
    inter = polygon_area(poly) * dz
    union = float(np.prod(a.size) + np.prod(b.size)) - inter
    return inter / union if union > 0 else 0.0


def iou_matrix(gt: Fragment, pred: Fragment) -> np.ndarray:
    """float64 (G, P) IoU between the boxed nodes of ``gt`` and ``pred`` (fragment order; a node
    without a box has IoU 0 with everything). Only pairs whose bounding boxes meet are clipped."""
    out = np.zeros((len(gt.nodes), len(pred.nodes)))
    g_lo, g_hi, g_ok = _aabbs(gt)
    p_lo, p_hi, p_ok = _aabbs(pred)
    meet = ((g_lo[:, None] < p_hi[None]) & (p_lo[None] < g_hi[:, None])).all(axis=-1) & g_ok[:, None] & p_ok[None]
    g_aligned = np.array([n.box is not None and n.box.yaw == 0.0 for n in gt.nodes], dtype=bool)
    p_aligned = np.array([n.box is not None and n.box.yaw == 0.0 for n in pred.nodes], dtype=bool)
    both = meet & g_aligned[:, None] & p_aligned[None]
    if both.any():  # axis-aligned pairs (all of ScanNet): the boxes are their own bounding boxes
        inter = np.prod(np.clip(np.minimum(g_hi[:, None], p_hi[None]) - np.maximum(g_lo[:, None], p_lo[None]), 0, None), axis=-1)
        union = np.prod(g_hi - g_lo, axis=1)[:, None] + np.prod(p_hi - p_lo, axis=1)[None] - inter
        out[both] = (inter / np.maximum(union, 1e-12))[both]
    for i, j in zip(*np.nonzero(meet & ~both)):
        out[i, j] = box_iou(gt.nodes[i].box, pred.nodes[j].box)
    return out


def _aabbs(fragment: Fragment) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lo (N, 3), hi (N, 3), has_box (N,) bool) of each node's box corners."""
    n = len(fragment.nodes)
    lo, hi, ok = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n, dtype=bool)
    for i, node in enumerate(fragment.nodes):
        if node.box is not None:
            c = node.box.corners()
            lo[i], hi[i], ok[i] = c.min(axis=0), c.max(axis=0), True
    return lo, hi, ok


def match_boxes_iou(gt: Fragment, pred: Fragment, min_iou: float = 0.25) -> list[tuple[str, str]]:
    """Ground-truth correspondences (gt node id, pred node id) by 3D box IoU, one-to-one by the
    Hungarian algorithm (maximum total IoU), pairs below ``min_iou`` dropped; sorted by gt id."""
    if not gt.nodes or not pred.nodes:
        return []
    iou = iou_matrix(gt, pred)
    rows, cols = linear_sum_assignment(-iou)
    pairs = [(gt.nodes[i].id, pred.nodes[j].id) for i, j in zip(rows, cols) if iou[i, j] >= min_iou]
    return sorted(pairs)


# -- perturbed ("predicted") layouts -----------------------------------------------------------------

def perturb_layout(fragment: Fragment, rng: np.random.Generator, *, centre_jitter: float = 0.05,
                   size_jitter: float = 0.1, p_drop: float = 0.1, p_split: float = 0.05, p_label: float = 0.1,
                   p_spurious: float = 0.05, method: str = "perturbed-ground-truth") -> Fragment:
    """A fake instance-segmentation output of a layout: per object, dropped with ``p_drop``,
    split in two along its longer side with ``p_split``, else its box jittered (centre: Gaussian
    std ``centre_jitter`` m; size: relative std ``size_jitter``) and its label swapped for
    another of the scene's labels with ``p_label``; plus ``p_spurious`` x N spurious boxes. Every
    predicted object gets a ``score`` and a fresh id (predictions know nothing of the ground
    truth's ids), in shuffled order. Attribute ``source`` names ``method``."""
    labels = sorted({n.label for n in fragment.nodes if n.label})
    out: list[Node] = []
    boxed = [n for n in fragment.nodes if n.box is not None]

    def jitter(box: Box) -> Box:
        size = np.maximum(box.size * (1.0 + rng.normal(0.0, size_jitter, 3)), 0.02)
        return Box(center=box.center + rng.normal(0.0, centre_jitter, 3), size=size, yaw=box.yaw)

    for n in boxed:
        u = rng.random()
        if u < p_drop:
            continue
        label = n.label
        if labels and rng.random() < p_label:
            label = str(labels[int(rng.integers(len(labels)))])
        attrs = {k: v for k, v in n.attributes.items() if k == "rgb"}
        if u < p_drop + p_split:
            axis = 0 if n.box.size[0] >= n.box.size[1] else 1
            direction = geometry.yaw_matrix(n.box.yaw)[:, axis]
            half = n.box.size.copy()
            half[axis] /= 2.0
            for sign in (-1.0, 1.0):
                part = Box(center=n.box.center + sign * direction * half[axis] / 2.0, size=half, yaw=n.box.yaw)
                out.append(Node(id="?", box=jitter(part), label=label,
                                attributes={**attrs, "score": f"{rng.uniform(0.3, 0.8):.4f}"}))
        else:
            out.append(Node(id="?", box=jitter(n.box), label=label,
                            attributes={**attrs, "score": f"{rng.uniform(0.5, 1.0):.4f}"}))
    if boxed:
        lo = np.min([n.box.center - n.box.size / 2 for n in boxed], axis=0)
        hi = np.max([n.box.center + n.box.size / 2 for n in boxed], axis=0)
        for _ in range(int(rng.binomial(len(boxed), p_spurious))):
            size = rng.uniform(0.2, 1.0, 3)
            out.append(Node(id="?", box=Box(center=rng.uniform(lo, hi), size=size), label=labels[int(rng.integers(len(labels)))] if labels else None,
                            attributes={"score": f"{rng.uniform(0.1, 0.5):.4f}"}))
    order = rng.permutation(len(out))
    nodes = tuple(out[int(k)].replace(id=str(i)) for i, k in enumerate(order))
    attrs = {k: v for k, v in fragment.attributes.items() if k not in ("derived", "real_text")}
    attrs["source"] = method
    return Fragment(nodes=nodes, map_id=fragment.map_id, frame=fragment.frame, attributes=attrs, limits=fragment.limits)


def layout_json(fragment: Fragment) -> dict:
    """A boxed fragment as a ScanNet layout JSON object (the shared/data format, plus ``score``)."""
    objects = []
    for n in fragment.nodes:
        if n.box is None:
            continue
        c = n.box.corners()
        obj = {"id": int(n.id) if n.id.isdigit() else n.id, "label": n.label or "",
               "centroid": [round(float(v), 5) for v in n.box.center],
               "bbox_center": [round(float(v), 5) for v in n.box.center], "bbox_size": [round(float(v), 5) for v in n.box.size],
               "aabb_min": [round(float(v), 5) for v in c.min(axis=0)], "aabb_max": [round(float(v), 5) for v in c.max(axis=0)]}
        if n.attributes.get("rgb"):
            obj["rgb"] = [int(v) for v in n.attributes["rgb"].split(",")]
        if "score" in n.attributes:
            obj["score"] = float(n.attributes["score"])
        objects.append(obj)
    scan = fragment.attributes.get("scan_id") or fragment.frame
    out = {"scene": scan, "objects": objects}
    for k in ("scene_type", "source"):
        if fragment.attributes.get(k):
            out[k] = fragment.attributes[k]
    return out


def write_perturbed_layouts(src_dir: str | os.PathLike, out_dir: str | os.PathLike, seed: int, *,
                            limit: int | None = None, **perturb: float) -> list[Path]:
    """Write a perturbed copy of every layout JSON in ``src_dir`` (sorted; the first ``limit``)
    into ``out_dir``, same file names. Each file's perturbation is seeded by (``seed``, its name)."""
    from sgalign_client.io.scannet import load_scannet_layout

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for path in sorted(Path(src_dir).glob("*.json"))[:limit]:
        rng = np.random.default_rng([seed, zlib.crc32(path.name.encode())])
        pred = perturb_layout(load_scannet_layout(path), rng, **perturb)
        target = out / path.name
        target.write_text(json.dumps(layout_json(pred)))
        written.append(target)
    return written


# -- pairs -------------------------------------------------------------------------------------------

def make_predicted_pair(gt: Fragment, pred: Fragment, rng: np.random.Generator, *, transform: str = "random",
                        min_iou: float = 0.25, min_volume_share: float = P.DEFAULT_MIN_VOLUME_SHARE,
                        overlap_range: tuple[float, float] = P.DEFAULT_OVERLAP_RANGE, min_nodes: int = 2,
                        tries: int = 4, matches: Sequence[tuple[str, str]] | None = None) -> ScenePair | None:
    """One positive pair: the source cut from ``gt``, the reference cut from ``pred`` (same scan,
    same frame) by the same region split, then transformed. Overlap is measured on the ground truth
    (share of the source's object volume also in the reference region); correspondences are the
    IoU matches whose gt object is in the source and whose predicted object is in the reference."""
    matches = match_boxes_iou(gt, pred, min_iou) if matches is None else matches
    lo, hi = overlap_range
    for _ in range(max(1, tries)):
        split = P._split(gt, rng)
        if split is None:
            return None
        src_slab, ref_slab = split
        source = P.crop_scan(gt, src_slab, "source", min_points=0, min_volume_share=min_volume_share)
        gt_ref = P.crop_scan(gt, ref_slab, "reference", min_points=0, min_volume_share=min_volume_share)
        reference = P.crop_scan(pred, ref_slab, "reference", min_points=0, min_volume_share=min_volume_share)
        if len(source.nodes) < min_nodes or len(reference.nodes) < min_nodes:
            continue
        overlap = P._overlap(gt, src_slab, ref_slab, set(source.node_ids), set(gt_ref.node_ids))
        src_ids, ref_ids = set(source.node_ids), set(reference.node_ids)
        corr = tuple(sorted((g, p) for g, p in matches if g in src_ids and p in ref_ids))
        if not corr or not (lo <= overlap <= hi):
            continue
        T = P.sample_transform(rng, transform)
        reference = P.shuffle_nodes(geometry.transform_fragment(T, reference), rng)
        source = P.shuffle_nodes(source, rng)
        meta = {"overlap": overlap, "direction": [float(v) for v in src_slab.direction], "cut_source": src_slab.hi,
                "cut_reference": ref_slab.lo, "transform": transform, "mode": "predicted", "min_iou": min_iou,
                "reference_source": pred.attributes.get("source", "")}
        return ScenePair(source=source, reference=reference, correspondences=corr, overlap=True, T_ref_from_src=T,
                         scan_id=P.scan_id_of(gt), derived=P._derived_letters(source) | P._derived_letters(reference), meta=meta)
    return None


def make_predicted_pairs(gt_scans: Sequence[Fragment], pred_scans: Sequence[Fragment], n_pairs: int, seed: int, *,
                         negatives: bool = True, transform: str = "random", derive: Iterable[str] = (), text=None,
                         min_iou: float = 0.25, min_volume_share: float = P.DEFAULT_MIN_VOLUME_SHARE,
                         overlap_range: tuple[float, float] = P.DEFAULT_OVERLAP_RANGE,
                         max_attempts: int | None = None) -> list[ScenePair]:
    """``n_pairs`` positives (ground-truth source, predicted reference; scans joined by scan id,
    sorted) and as many negatives (ground-truth sub-scan of one scan, predicted of another).
    Deterministic for ``seed``; scans present on one side only are ignored."""
    preds = {P.scan_id_of(p): p for p in pred_scans}
    pairs_in = [(g, preds[P.scan_id_of(g)]) for g in sorted(gt_scans, key=P.scan_id_of) if P.scan_id_of(g) in preds]
    if not pairs_in:
        raise ValueError("pred_scans: no predicted layout shares a scan id with the ground truth")
    letters = P.parse_derive(derive)
    rng = np.random.default_rng(seed)
    matches: dict[str, list[tuple[str, str]]] = {}
    out: list[ScenePair] = []
    limit = (50 * n_pairs + 100) if max_attempts is None else max_attempts
    order = rng.permutation(len(pairs_in))
    attempts = 0
    while len(out) < n_pairs:
        if attempts >= limit:
            raise ValueError(f"gt_scans: only {len(out)} of {n_pairs} predicted pairs in {attempts} attempts")
        gt, pred = pairs_in[order[attempts % len(order)]]
        attempts += 1
        sid = P.scan_id_of(gt)
        if sid not in matches:
            matches[sid] = match_boxes_iou(gt, pred, min_iou)
        pair = make_predicted_pair(gt, pred, rng, transform=transform, min_iou=min_iou, min_volume_share=min_volume_share,
                                   overlap_range=overlap_range, matches=matches[sid])
        if pair is not None:
            out.append(P._with_derived(pair, letters, rng, text))
    if negatives and n_pairs:
        rooms = [P.room_of(P.scan_id_of(g)) for g, _ in pairs_in]
        if len(set(rooms)) < 2:
            raise ValueError("gt_scans: negative pairs need scans of at least two distinct rooms (pass negatives=False)")
        for _ in range(n_pairs):
            while True:
                i, j = rng.choice(len(pairs_in), size=2, replace=False)
                if rooms[i] != rooms[j]:
                    break
            pair = P.make_negative_pair(pairs_in[i][0], pairs_in[j][1], rng, transform=transform, min_points=0,
                                        min_volume_share=min_volume_share)
            out.append(P._with_derived(pair, letters, rng, text))
    return out
