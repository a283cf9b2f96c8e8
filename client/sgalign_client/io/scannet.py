"""ScanNet importers: per-scan layout JSONs (boxes, labels, mean colour) and labelled vertex clouds
(points, camera colour), joined by objectId with layouts and ScanRefer/Nr3D text."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from sgalign_client.fragment import Box, Fragment, Node, ValidationError
from sgalign_client.io.scannet_text import SceneText, attach_text


def load_scannet_layout(path: str | os.PathLike, *, map_id: str = "", session: str = "") -> Fragment:
    """One ScanNet layout JSON -> a fragment with one node per annotated object.

    Nodes get id = str(objectId), the box (``bbox_center``/``bbox_size``, yaw 0, ScanNet's
    axis-aligned frame), the raw category as ``label`` and the mean colour as attribute ``rgb``
    ("r,g,b"). Captions, referrals and edges are not in the file: see the derivers.
    The scan id is kept as fragment attribute ``scan_id``; ``source`` (ground-truth or a
    method's name) and, for predicted layouts, each object's ``score`` are kept as attributes.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except ValueError as e:
        raise ValidationError(str(path), f"not valid JSON: {e}") from None
    if not isinstance(data, dict) or not isinstance(data.get("objects"), list):
        raise ValidationError(str(path), "not a ScanNet layout (needs an 'objects' list)")
    scan = str(data.get("scene") or path.stem)
    nodes = []
    for i, obj in enumerate(data["objects"]):
        where = f"{path.name}: objects[{i}]"
        try:
            center = np.asarray(obj["bbox_center"], dtype=np.float64)
            size = np.asarray(obj["bbox_size"], dtype=np.float64)
            attrs = {}
            if "rgb" in obj:
                attrs["rgb"] = ",".join(str(int(round(float(c)))) for c in obj["rgb"])
            if "score" in obj:
                attrs["score"] = f"{float(obj['score']):.4f}"
            if "centroid" in obj:
                attrs["centroid"] = ",".join(f"{float(c):.5f}" for c in obj["centroid"])
            nodes.append(Node(id=str(obj["id"]), box=Box(center=center, size=size), label=str(obj.get("label", "")) or None,
                              attributes=attrs))
        except (KeyError, TypeError, ValueError) as e:
            raise ValidationError(where, f"bad object: {e}") from None
    attrs = {"scan_id": scan, "dataset": "scannet-layouts"}
    for k in ("scene_type", "source"):
        if data.get(k):
            attrs[k] = str(data[k])
    return Fragment(nodes=tuple(nodes), map_id=map_id, session=session, frame=scan, attributes=attrs)


def layout_rgb(node: Node) -> np.ndarray | None:
    """The mean colour a layout importer stored on a node, uint8 (3,), or None."""
    value = node.attributes.get("rgb")
    if not value:
        return None
    return np.array([int(v) for v in value.split(",")], dtype=np.uint8)


#: NYU40 class names by id (index 0 = unannotated), as in ScanNet's scannetv2-labels.combined.tsv.
NYU40_CLASSES: tuple[str, ...] = (
    "unannotated", "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window",
    "bookshelf", "picture", "counter", "blinds", "desk", "shelves", "curtain", "dresser", "pillow",
    "mirror", "floor mat", "clothes", "ceiling", "books", "refrigerator", "television", "paper",
    "towel", "shower curtain", "box", "whiteboard", "person", "night stand", "toilet", "sink", "lamp",
    "bathtub", "bag", "otherstructure", "otherfurniture", "otherprop",
)


def nyu40_name(nyu40_id: int) -> str:
    """The NYU40 class name of an id, or ``"nyu40:<id>"`` outside 0..40."""
    return NYU40_CLASSES[nyu40_id] if 0 <= nyu40_id < len(NYU40_CLASSES) else f"nyu40:{nyu40_id}"


def group_points(ids: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """``ids`` int (N,) -> ``[(id, row indices int64 (n,)), ...]`` sorted by id, rows in file order."""
    order = np.argsort(ids, kind="stable")
    uniq, starts = np.unique(ids[order], return_index=True)
    bounds = list(starts[1:]) + [len(order)]
    return [(int(u), order[s:e]) for u, s, e in zip(uniq, starts, bounds)]


def majority(values: np.ndarray) -> int:
    """The most frequent value of an int array (smallest value on ties)."""
    uniq, counts = np.unique(values, return_counts=True)
    return int(uniq[np.argmax(counts)])


def subsample_rows(rows: np.ndarray, max_points: int | None, object_id: int, seed: int = 0) -> np.ndarray:
    """At most ``max_points`` of ``rows`` (int64 (n,)): a uniform subsample seeded by ``seed`` and
    the object id (the same file gives the same points every time), kept in file order."""
    if max_points is None or len(rows) <= max_points:
        return rows
    rng = np.random.default_rng([seed, object_id & 0x7FFFFFFF])
    return rows[np.sort(rng.choice(len(rows), size=max_points, replace=False))]


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path) as data:
            arrays = {k: np.asarray(data[k]) for k in ("xyz", "rgb", "object_id", "nyu40") if k in data.files}
    except (OSError, ValueError) as e:
        raise ValidationError(str(path), f"not a readable npz: {e}") from None
    missing = {"xyz", "rgb", "object_id", "nyu40"} - set(arrays)
    if missing:
        raise ValidationError(str(path), f"not a ScanNet points file: missing arrays {sorted(missing)}")
    arrays["object_id"], arrays["nyu40"] = arrays["object_id"].reshape(-1), arrays["nyu40"].reshape(-1)
    n = arrays["xyz"].shape[0]
    for name, shape in (("xyz", (n, 3)), ("rgb", (n, 3)), ("object_id", (n,)), ("nyu40", (n,))):
        if arrays[name].shape != shape:
            raise ValidationError(f"{path.name}: {name}", f"must have shape {shape}, got {arrays[name].shape}")
    return arrays


def load_scannet_points(
    npz_path: str | os.PathLike,
    layout: str | os.PathLike | Fragment | None = None,
    text: SceneText | None = None,
    *,
    min_points: int = 1,
    max_points: int | None = None,
    scan_id: str | None = None,
    map_id: str = "",
    session: str = "",
) -> Fragment:
    """A ScanNet labelled vertex cloud (``.npz``) -> one node per objectId >= 0.

    The npz holds ``xyz`` float32 (N, 3) metres, ``rgb`` uint8 (N, 3) real camera colour,
    ``object_id`` int (N,) (ScanNet objectId, -1 = no object) and ``nyu40`` uint8 (N,).

    Each node: id = str(objectId), ``points`` float32 (n, 3) and ``colors`` uint8 (n, 3) of its
    vertices; ``box`` and ``label`` from the layout node with the same id when ``layout`` (a path
    or an already loaded layout fragment) is given, else the axis-aligned box of the points and the
    NYU40 class name of the object's majority ``nyu40`` value; attribute ``nyu40`` (the id).
    Captions and referrals come from ``text`` (see :mod:`sgalign_client.io.scannet_text`).
    Objects with fewer than ``min_points`` points are dropped; their count is kept as fragment
    attribute ``dropped_small_objects``. ``max_points`` keeps at most that many points of an object
    (:func:`subsample_rows`; node attribute ``points_total`` keeps the original count), for
    full-resolution scans whose walls and floors pass the fragment's point limit.
    ``scan_id`` defaults to the layout's scan, else the file stem.
    """
    path = Path(npz_path)
    arrays = _read_npz(path)
    xyz, rgb, object_id, nyu40 = (arrays[k] for k in ("xyz", "rgb", "object_id", "nyu40"))
    layout_frag = load_scannet_layout(layout) if isinstance(layout, (str, os.PathLike)) else layout
    layout_nodes = {nd.id: nd for nd in layout_frag.nodes} if layout_frag is not None else {}
    scan = scan_id or (layout_frag.attributes.get("scan_id") if layout_frag is not None else None) or path.stem
    nodes, dropped = [], 0
    for oid, rows in group_points(object_id.astype(np.int64)):
        if oid < 0:
            continue
        if len(rows) < min_points:
            dropped += 1
            continue
        node_id = str(oid)
        cls = majority(nyu40[rows])
        ref = layout_nodes.get(node_id)
        attrs = {**(dict(ref.attributes) if ref is not None else {}), "nyu40": str(cls)}
        kept = subsample_rows(rows, max_points, oid)
        if len(kept) < len(rows):
            attrs["points_total"] = str(len(rows))
        pts = xyz[rows].astype(np.float32)  # the box spans every point, kept or not
        box = ref.box if ref is not None and ref.box is not None else Box.from_points(pts)
        pts = pts if len(kept) == len(rows) else xyz[kept].astype(np.float32)
        nodes.append(Node(
            id=node_id, points=pts, colors=rgb[kept].astype(np.uint8), box=box,
            label=ref.label if ref is not None and ref.label else nyu40_name(cls),
            attributes=attrs,
        ))
    # box_source "layout": objects the layout lacks still get the box of their points
    attrs = {"scan_id": scan, "dataset": "scannet-points", "box_source": "layout" if layout_frag is not None else "points"}
    if layout_frag is not None and layout_frag.attributes.get("scene_type"):
        attrs["scene_type"] = layout_frag.attributes["scene_type"]
    if dropped:
        attrs["dropped_small_objects"] = str(dropped)
    fragment = Fragment(nodes=tuple(nodes), map_id=map_id, session=session, frame=scan, attributes=attrs)
    return attach_text(fragment, text, scan) if text is not None else fragment
