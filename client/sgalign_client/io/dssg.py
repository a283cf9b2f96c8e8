"""3DSSG relationship graphs (``relationships_validation.json`` / ``relationships_train.json``).

The file is ``{"scans": [{"scan": id, "split": k, "objects": {objId: label}, "relationships":
[[subject, object, rel_id, rel_name], ...]}, ...]}``; each 3RScan scan is cut into several
sub-graphs (splits). Some releases store ``objects`` and ``relationships`` as Python-literal
strings; those are parsed with :func:`ast.literal_eval` (never ``eval``).

The graphs carry no geometry, so a node would carry no modality at all. With
``label_captions=True`` (the default for this importer) each node gets a caption derived from its
label (``"a toilet"``), and the fragment records it: ``attributes["derived"] = "T"``. Derived
modalities are never silent.
"""

from __future__ import annotations

import ast
import json
import os
from pathlib import Path
from typing import Iterable

from sgalign_client.fragment import Edge, Fragment, Node, ValidationError


def label_caption(label: str) -> str:
    """``"toilet"`` -> ``"a toilet"``, ``"armchair"`` -> ``"an armchair"``."""
    label = " ".join(label.split())
    return f"{'an' if label[:1].lower() in 'aeiou' else 'a'} {label}"


def _literal(value: object, expect: type, where: str) -> object:
    if isinstance(value, str):
        try:
            value = ast.literal_eval(value)
        except (ValueError, SyntaxError) as e:
            raise ValidationError(where, f"not a Python literal: {e}") from None
    if not isinstance(value, expect):
        raise ValidationError(where, f"must be a {expect.__name__}, got {type(value).__name__}")
    return value


def read_3dssg(json_path: str | os.PathLike) -> list[dict]:
    """The file's ``scans`` entries with ``objects`` a ``{str(objId): label}`` dict and
    ``relationships`` a list of ``(subject, object, rel_id, rel_name)`` tuples, in file order."""
    path = Path(json_path)
    try:
        data = json.loads(path.read_text())
    except ValueError as e:
        raise ValidationError(str(path), f"not valid JSON: {e}") from None
    scans = data.get("scans") if isinstance(data, dict) else None
    if not isinstance(scans, list):
        raise ValidationError(str(path), "not a 3DSSG relationships file (needs a 'scans' list)")
    out = []
    for i, entry in enumerate(scans):
        where = f"{path.name}: scans[{i}]"
        if not isinstance(entry, dict) or "scan" not in entry:
            raise ValidationError(where, "needs a 'scan' id")
        objects = _literal(entry.get("objects", {}), dict, f"{where}.objects")
        rels = _literal(entry.get("relationships", []), list, f"{where}.relationships")
        parsed = []
        for j, r in enumerate(rels):
            if not isinstance(r, (list, tuple)) or len(r) != 4:
                raise ValidationError(f"{where}.relationships[{j}]", "must be [subject, object, rel_id, rel_name]")
            parsed.append((str(int(r[0])), str(int(r[1])), int(r[2]), str(r[3])))
        out.append({"scan": str(entry["scan"]), "split": entry.get("split"),
                    "objects": {str(int(k)): str(v) for k, v in objects.items()}, "relationships": parsed})
    return out


def _sort_ids(ids: Iterable[str]) -> list[str]:
    return sorted(ids, key=lambda s: (len(s), s))  # numeric order for non-negative integer strings


def graph_fragment(scan: str, split: object, objects: dict[str, str], relationships: list[tuple[str, str, int, str]],
                   *, label_captions: bool = True, map_id: str = "", session: str = "") -> Fragment:
    """One 3DSSG (sub-)graph -> a fragment: node id = str(objId), label, optional label caption;
    edges ``subject --rel_name--> object``. Self-loops and relationships naming unknown objects
    (both occur in the real files) and repeated relationships are dropped and counted in
    ``attributes["dropped_edges"]``."""
    if not label_captions:
        raise ValidationError("label_captions", "3DSSG graphs have no geometry: without label captions a node has no modality")
    nodes = tuple(Node(id=oid, label=objects[oid], caption=label_caption(objects[oid]) if objects[oid].strip() else "an object")
                  for oid in _sort_ids(objects))
    edges, seen, dropped = [], set(), 0
    for subj, obj, _rel_id, name in relationships:
        if subj == obj or subj not in objects or obj not in objects or not name.strip():
            dropped += 1
            continue
        if (subj, obj, name) in seen:
            dropped += 1
            continue
        seen.add((subj, obj, name))
        edges.append(Edge(source=subj, target=obj, relation=name))
    attrs = {"scan_id": scan, "dataset": "3dssg", "derived": "T"}
    if split is not None:
        attrs["split"] = str(split)
    if dropped:
        attrs["dropped_edges"] = str(dropped)
    return Fragment(nodes=nodes, edges=tuple(edges), map_id=map_id, session=session, frame=scan, attributes=attrs)


def load_3dssg(json_path: str | os.PathLike, scan: str | None = None, split: int | str | None = None, *,
               label_captions: bool = True, map_id: str = "", session: str = "") -> list[Fragment]:
    """One fragment per ``(scan, split)`` entry of a 3DSSG relationships file, in file order,
    optionally only those of ``scan`` and/or ``split``. Raises when the selection is empty."""
    entries = read_3dssg(json_path)
    chosen = [e for e in entries if (scan is None or e["scan"] == scan) and (split is None or str(e["split"]) == str(split))]
    if not chosen:
        what = " ".join(f"{k} {v!r}" for k, v in (("scan", scan), ("split", split)) if v is not None)
        raise ValidationError(str(json_path), f"no 3DSSG graph for {what}")
    return [graph_fragment(e["scan"], e["split"], e["objects"], e["relationships"], label_captions=label_captions,
                           map_id=map_id, session=session) for e in chosen]


def merge_scan(entries: list[dict], scan: str, *, label_captions: bool = True, map_id: str = "",
               session: str = "") -> Fragment:
    """The whole graph of one scan from :func:`read_3dssg` entries: the union of its splits'
    objects (by id) and relationships (deduplicated), in file order."""
    mine = [e for e in entries if e["scan"] == scan]
    if not mine:
        raise ValidationError("scan", f"no 3DSSG graph for scan {scan!r}")
    objects: dict[str, str] = {}
    rels: list[tuple[str, str, int, str]] = []
    for e in mine:
        objects.update(e["objects"])
        rels.extend(e["relationships"])
    rels = list({(s, o, name): (s, o, rid, name) for s, o, rid, name in rels}.values())  # splits overlap
    frag = graph_fragment(scan, None, objects, rels, label_captions=label_captions, map_id=map_id, session=session)
    return frag.replace(attributes={**frag.attributes, "splits": str(len(mine))})


def load_3dssg_scan(json_path: str | os.PathLike, scan: str | None = None, *, label_captions: bool = True,
                    map_id: str = "", session: str = "") -> Fragment:
    """The whole graph of one scan (default: the file's first), see :func:`merge_scan`."""
    entries = read_3dssg(json_path)
    if not entries:
        raise ValidationError(str(json_path), "holds no 3DSSG graph")
    scan = scan if scan is not None else entries[0]["scan"]
    try:
        return merge_scan(entries, scan, label_captions=label_captions, map_id=map_id, session=session)
    except ValidationError as e:
        raise ValidationError(str(json_path), e.reason) from None


def load_3dssg_scans(json_path: str | os.PathLike, *, label_captions: bool = True) -> list[Fragment]:
    """One merged graph per scan (in order of first appearance)."""
    entries = read_3dssg(json_path)
    scans = list(dict.fromkeys(e["scan"] for e in entries))
    return [merge_scan(entries, s, label_captions=label_captions) for s in scans]


def load_3dssg_training_graphs(json_path: str | os.PathLike, *, label_captions: bool = True) -> list[Fragment]:
    """Every scan/split graph of the file (for training structure/text encoders), in file order;
    :func:`load_3dssg_scans` gives one merged graph per scan instead."""
    return load_3dssg(json_path, label_captions=label_captions)
