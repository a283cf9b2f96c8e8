"""3RScan labelled points in the layout of SGAligner's published example data (``data.npy``).

One row per point, a numpy structured array with fields (see :data:`RSCAN_DTYPE`):
``x, y, z`` float32 metres, ``red, green, blue`` uint8, ``objectId`` int16 (0 = unlabelled),
``globalId`` int16 (3RScan class id), ``NYU40``, ``Eigen13``, ``RIO27`` uint8 (class ids).

In this layout ``red, green, blue`` are the annotation's per-class **label colours**, not camera
colour. They are never put into :attr:`Node.colors`: an encoder fed them as appearance would be
fed the class. Nodes therefore carry points without colour.

Optional joins: a 3DSSG relationships JSON (edges, by scan id; see :mod:`sgalign_client.io.dssg`)
and the 3RScan class mapping CSV (``3rscan-v2-semantic-classes-mapping.csv``: globalId -> name).
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np

from sgalign_client.fragment import Box, Edge, Fragment, Node, ValidationError
from sgalign_client.io.dssg import read_3dssg
from sgalign_client.io.scannet import group_points, majority, nyu40_name, subsample_rows

#: The structured dtype of SGAligner's 3RScan ``data.npy``.
RSCAN_DTYPE = np.dtype([
    ("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
    ("red", "u1"), ("green", "u1"), ("blue", "u1"),
    ("objectId", "<i2"), ("globalId", "<i2"),
    ("NYU40", "u1"), ("Eigen13", "u1"), ("RIO27", "u1"),
])


def read_class_mapping(csv_path: str | os.PathLike) -> dict[int, str]:
    """3RScan class mapping CSV -> ``{globalId: label}``. The file opens with a free-text
    preamble; the table starts at the row whose first cell is ``Global ID``."""
    path = Path(csv_path)
    out: dict[int, str] = {}
    with open(path, newline="") as f:
        rows = csv.reader(f)
        for row in rows:
            if row and row[0].strip() == "Global ID":
                break
        else:
            raise ValidationError(str(path), "not a 3RScan class mapping (no 'Global ID' header row)")
        for i, row in enumerate(rows):
            if not row or not row[0].strip():
                continue
            try:
                out[int(row[0])] = row[1].strip()
            except (ValueError, IndexError) as e:
                raise ValidationError(f"{path.name}: table row {i + 1}", f"bad class row: {e}") from None
    return out


def _read_points(npy_path_or_array: str | os.PathLike | np.ndarray) -> np.ndarray:
    if isinstance(npy_path_or_array, np.ndarray):
        arr, where = npy_path_or_array, "array"
    else:
        where = str(npy_path_or_array)
        try:
            arr = np.load(npy_path_or_array, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise ValidationError(where, f"not a readable .npy: {e}") from None
    if arr.dtype.names is None:
        raise ValidationError(where, f"not a 3RScan structured array (dtype {arr.dtype} has no fields)")
    missing = [n for n in RSCAN_DTYPE.names if n not in arr.dtype.names]
    if missing:
        raise ValidationError(where, f"not a 3RScan points array: missing fields {missing}")
    for name in RSCAN_DTYPE.names:
        if arr.dtype[name].kind not in "iuf":
            raise ValidationError(f"{where}: {name}", f"must be numeric, got {arr.dtype[name]}")
    return arr.reshape(-1)


def default_scan_id(npy_path: str | os.PathLike) -> str:
    """SGAligner stores ``<root>/<scan_id>/data.npy``: the folder name, else the file stem."""
    p = Path(npy_path)
    return p.parent.name if p.stem == "data" else p.stem


def _scan_relationships(json_path: str | os.PathLike, scan_id: str, split: int | str | None
                        ) -> tuple[dict[str, str], list[tuple[str, str, str]]]:
    entries = [e for e in read_3dssg(json_path)
               if e["scan"] == scan_id and (split is None or str(e["split"]) == str(split))]
    if not entries:
        raise ValidationError(str(json_path), f"no 3DSSG graph for scan {scan_id!r}" + (f" split {split!r}" if split is not None else ""))
    objects: dict[str, str] = {}
    rels: dict[tuple[str, str, str], None] = {}
    for e in entries:
        objects.update(e["objects"])
        for s, o, _rid, name in e["relationships"]:
            rels[(s, o, name)] = None
    return objects, list(rels)


def load_3rscan_points(
    npy_path_or_array: str | os.PathLike | np.ndarray,
    relationships: str | os.PathLike | None = None,
    scan_id: str | None = None,
    class_mapping_csv: str | os.PathLike | None = None,
    *,
    split: int | str | None = None,
    min_points: int = 1,
    max_points: int | None = None,
    map_id: str = "",
    session: str = "",
) -> Fragment:
    """3RScan labelled points -> one node per ``objectId`` > 0.

    Each node: id = str(objectId); ``points`` float32 (n, 3); **no colours** (the file's colours
    are label colours); ``box`` = the axis-aligned box of its points; ``label`` = the class name of
    its majority ``globalId`` from the class mapping CSV when given, else its 3DSSG label when
    ``relationships`` is given, else the NYU40 class name; attributes ``global_id``, ``nyu40``,
    ``eigen13``, ``rio27`` (majority ids).

    ``relationships`` (a 3DSSG JSON) adds edges ``subject --rel_name--> object`` of ``scan_id``
    (all its splits, deduplicated, unless ``split`` is given) between objects present in the
    points; edges to absent objects and self-loops are dropped and counted in
    ``attributes["dropped_edges"]``. ``scan_id`` defaults to :func:`default_scan_id`.
    ``min_points`` / ``max_points`` as in :func:`~sgalign_client.io.scannet.load_scannet_points`.
    """
    arr = _read_points(npy_path_or_array)
    if scan_id is None:
        scan_id = default_scan_id(npy_path_or_array) if not isinstance(npy_path_or_array, np.ndarray) else ""
    if relationships is not None and not scan_id:
        raise ValidationError("scan_id", "needed to join a 3DSSG relationships file with an array")
    xyz = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float32)  # (N, 3)
    class_names = read_class_mapping(class_mapping_csv) if class_mapping_csv is not None else {}
    dssg_objects, dssg_rels = _scan_relationships(relationships, scan_id, split) if relationships is not None else ({}, [])
    nodes, dropped_small = [], 0
    for oid, rows in group_points(arr["objectId"].astype(np.int64)):
        if oid <= 0:
            continue
        if len(rows) < min_points:
            dropped_small += 1
            continue
        ids = {name: majority(arr[field][rows]) for name, field in
               (("global_id", "globalId"), ("nyu40", "NYU40"), ("eigen13", "Eigen13"), ("rio27", "RIO27"))}
        node_id = str(oid)
        label = class_names.get(ids["global_id"]) or dssg_objects.get(node_id) or nyu40_name(ids["nyu40"])
        attrs = {k: str(v) for k, v in ids.items()}
        kept = subsample_rows(rows, max_points, oid)
        if len(kept) < len(rows):
            attrs["points_total"] = str(len(rows))
        nodes.append(Node(id=node_id, points=xyz[kept], box=Box.from_points(xyz[rows]), label=label, attributes=attrs))
    present = {n.id for n in nodes}
    edges, dropped_edges = [], 0
    for s, o, name in dssg_rels:
        if s == o or s not in present or o not in present:
            dropped_edges += 1
            continue
        edges.append(Edge(source=s, target=o, relation=name))
    attrs = {"scan_id": scan_id, "dataset": "3rscan", "box_source": "points"}
    if dropped_small:
        attrs["dropped_small_objects"] = str(dropped_small)
    if relationships is not None:
        attrs["dropped_edges"] = str(dropped_edges)
        if split is not None:
            attrs["split"] = str(split)
    return Fragment(nodes=tuple(nodes), edges=tuple(edges), map_id=map_id, session=session, frame=scan_id, attributes=attrs)
