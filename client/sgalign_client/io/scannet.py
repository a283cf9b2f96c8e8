"""ScanNet importers: per-scan layout JSONs (boxes, labels, mean colour)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from sgalign_client.fragment import Box, Fragment, Node, ValidationError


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
