"""Hydra / spark_dsg dynamic scene graphs (JSON) <-> fragments.

Import keeps the **object layer** (layer 2, ``ObjectNodeAttributes``): one node per object with
id = its node symbol (``"O(12)"``), the box from ``bounding_box`` (centre, dimensions, yaw from
``world_R_center``; an invalid box becomes a zero-size box at ``position``), the label from the
graph's labelspace (else the ``semantic_label`` number as text) and attributes ``semantic_label``,
``name``, ``rgb`` ("r,g,b"), ``position`` and, when the object hangs under a place that hangs under a
room, ``room`` (the room's symbol). Object-object edges become edges; Hydra's are unlabelled, so
their relation is ``"connected to"``. Places, rooms, buildings and agents are not nodes: their
counts are kept as fragment attributes ``places``, ``rooms``, ``buildings``, ``agents``.

Two readers give the same result: the ``spark_dsg`` package (``DynamicSceneGraph.load``, used when
installed; it reads the old v1.0.0 layout and the current one with ``SPARK_DSG_header``) and a
plain-JSON reader of both layouts (used without the package, the client's optional extra).

Export (:func:`export_spark_dsg`) writes an object layer ``DynamicSceneGraph.load`` reads back:
position (box centre, else the centroid of points/mesh), bounding box, colour, semantic label with
a labelspace of the fragment's labels. What spark_dsg has no field for (the node id, label,
caption, referrals, attributes; directed edges and their relations) travels in the metadata under
``"sgalign"``, so ``load_spark_dsg(export_spark_dsg(f))`` gives back ids, boxes, text and edges.
Point clouds and meshes are not exported (spark_dsg objects reference the DSG mesh instead).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

from sgalign_client.fragment import Box, Edge, Fragment, Node, ValidationError
from sgalign_client.geometry import node_centroid

NO_SEMANTIC_LABEL = 4294967295  # spark_dsg's ObjectNodeAttributes.NO_SEMANTIC_LABEL (uint32 max)
OBJECT_RELATION = "connected to"
_INDEX_MASK = (1 << 56) - 1


@dataclass
class _Object:
    symbol: str
    position: np.ndarray  # float64 (3,)
    box: Box | None
    semantic_label: int | None
    name: str
    color: tuple[int, int, int] | None
    metadata: dict
    parent: int | None = None  # raw id of the parent (a place), when there is one


@dataclass
class _Graph:
    objects: list[_Object] = field(default_factory=list)
    edges: list[tuple[str, str, dict]] = field(default_factory=list)  # object-object, symbols
    counts: dict[str, int] = field(default_factory=dict)
    labelspace: dict[int, str] = field(default_factory=dict)
    rooms_of_places: dict[int, str] = field(default_factory=dict)  # place raw id -> room symbol
    metadata: dict = field(default_factory=dict)
    reader: str = ""


def symbol_str(raw_id: int) -> str:
    """A spark_dsg node id (uint64: category char in the top byte, index below) -> ``"O(12)"``."""
    return f"{chr(raw_id >> 56)}({raw_id & _INDEX_MASK})"


def _yaw_box(center, dims, R: np.ndarray) -> Box:
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    box = Box(center=np.asarray(center, np.float64), size=np.asarray(dims, np.float64),
              yaw=math.atan2(R[1, 0], R[0, 0]))
    if abs(R[2, 2] - 1.0) < 1e-6:
        return box
    # tilted: the gravity-aligned box of the rotated corners
    half = box.size / 2.0
    local = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * half
    return Box.from_points(local @ R.T + box.center)


def _quat_matrix(q: Mapping[str, float]) -> np.ndarray:
    w, x, y, z = (float(q.get(k, 0.0)) for k in ("w", "x", "y", "z"))
    n = math.sqrt(w * w + x * x + y * y + z * z) or 1.0
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _count(graph: _Graph, type_name: str, layer: int) -> None:
    key = "agents" if type_name == "AgentNodeAttributes" else {3: "places", 4: "rooms", 5: "buildings"}.get(layer)
    if key:
        graph.counts[key] = graph.counts.get(key, 0) + 1


def _read_with_package(path: Path) -> _Graph:
    import spark_dsg as dsg  # optional client extra

    g = dsg.DynamicSceneGraph.load(str(path))
    out = _Graph(reader="spark_dsg")
    out.metadata = dict(g.metadata.get() or {})
    for n in g.nodes:
        a = n.attributes
        _count(out, type(a).__name__, int(n.layer.layer))
        if int(n.layer.layer) == 4 and n.has_children():
            for child in n.children():
                out.rooms_of_places[int(child)] = str(n.id)
        if not isinstance(a, dsg.ObjectNodeAttributes) or int(n.layer.layer) != 2 or int(n.layer.partition) != 0:
            continue
        if n.has_parent() and int(g.get_node(n.get_parent()).layer.layer) == 4:  # hangs under a room directly
            out.rooms_of_places[int(n.get_parent())] = symbol_str(int(n.get_parent()))
        bb, box = a.bounding_box, None
        if bb.is_valid():
            # copy out at once: the bindings hand out views of temporaries
            box = _yaw_box(np.array(bb.world_P_center, np.float64), np.array(bb.dimensions, np.float64),
                           np.array(bb.world_R_center, np.float64))
        label = int(a.semantic_label)
        color = tuple(int(c) for c in np.asarray(a.color).reshape(-1)[:3])
        out.objects.append(_Object(symbol=str(n.id), position=np.array(a.position, np.float64), box=box,
                                   semantic_label=None if label == NO_SEMANTIC_LABEL else label, name=str(a.name),
                                   color=color, metadata=dict(a.metadata.get() or {}),
                                   parent=int(n.get_parent()) if n.has_parent() else None))
    for e in g.get_layer(dsg.DsgLayers.OBJECTS).edges:
        out.edges.append((symbol_str(int(e.source)), symbol_str(int(e.target)), dict(e.info.metadata.get() or {})))
    try:
        out.labelspace = {int(k): str(v) for k, v in g.get_labelspace(2, 0).labels_to_names.items()}
    except (AttributeError, RuntimeError, TypeError):
        out.labelspace = {}
    return out


def _read_json(path: Path) -> _Graph:
    """Both JSON layouts: v1.0.0 (``layer_ids``, AABB boxes with min/max, colours as lists) and the
    current one (``SPARK_DSG_header``, ``layer_keys``, boxes with dimensions, colours as r,g,b,a)."""
    try:
        data = json.loads(path.read_text())
    except ValueError as e:
        raise ValidationError(str(path), f"not valid JSON: {e}") from None
    if not isinstance(data, dict) or not isinstance(data.get("nodes"), list):
        raise ValidationError(str(path), "not a spark_dsg scene graph (needs a 'nodes' list)")
    out = _Graph(reader="json")
    meta = data.get("metadata") or {}
    out.metadata = {k: v for k, v in meta.items() if k != "labelspaces"}
    out.labelspace = {int(k): str(v) for k, v in (meta.get("labelspaces") or {}).get("_l2p0", [])}
    layer_of: dict[int, int] = {}
    for i, n in enumerate(data["nodes"]):
        try:
            raw, layer, attrs = int(n["id"]), int(n["layer"]), n["attributes"]
            layer_of[raw] = layer
            _count(out, attrs.get("type", ""), layer)
            if attrs.get("type") != "ObjectNodeAttributes" or layer != 2 or int(n.get("partition", 0)) != 0:
                continue
            bb, box = attrs.get("bounding_box") or {}, None
            if bb and bb.get("type", "INVALID") != "INVALID":
                dims = bb.get("dimensions")
                if dims is None:  # v1.0.0: min/max corners (float32 arithmetic, as spark_dsg does)
                    dims = np.asarray(bb["max"], np.float32) - np.asarray(bb["min"], np.float32)
                center = bb.get("world_P_center")
                if center is None:
                    center = (np.asarray(bb["max"], np.float32) + np.asarray(bb["min"], np.float32)) / 2
                center, dims = np.asarray(center, np.float32), np.asarray(dims, np.float32)
                box = _yaw_box(center, dims, _quat_matrix(bb.get("world_R_center") or {"w": 1.0}))
            color = attrs.get("color")
            if isinstance(color, dict):
                color = [color.get(c, 0) for c in ("r", "g", "b")]
            label = int(attrs.get("semantic_label", NO_SEMANTIC_LABEL))
            out.objects.append(_Object(symbol=symbol_str(raw), position=np.asarray(attrs["position"], np.float64), box=box,
                                       semantic_label=None if label == NO_SEMANTIC_LABEL else label,
                                       name=str(attrs.get("name", "")),
                                       color=tuple(int(c) for c in color[:3]) if color is not None else None,
                                       metadata=dict(attrs.get("metadata") or {})))
        except (KeyError, TypeError, ValueError, IndexError) as e:
            raise ValidationError(f"{path.name}: nodes[{i}]", f"bad node: {e!r}") from None
    objects = {o.symbol: o for o in out.objects}
    by_raw = {int(n["id"]): symbol_str(int(n["id"])) for n in data["nodes"]}
    for i, e in enumerate(data.get("edges") or []):
        try:
            s, t = int(e["source"]), int(e["target"])
        except (KeyError, TypeError, ValueError) as err:
            raise ValidationError(f"{path.name}: edges[{i}]", f"bad edge: {err!r}") from None
        ls, lt = layer_of.get(s), layer_of.get(t)
        if by_raw.get(s) in objects and by_raw.get(t) in objects:
            out.edges.append((by_raw[s], by_raw[t], dict((e.get("info") or {}).get("metadata") or {})))
        elif {ls, lt} == {2, 3}:  # object under a place: the place is the parent
            obj, place = (s, t) if ls == 2 else (t, s)
            if by_raw.get(obj) in objects:
                objects[by_raw[obj]].parent = place
        elif {ls, lt} == {3, 4}:
            place, room = (s, t) if ls == 3 else (t, s)
            out.rooms_of_places[place] = by_raw[room]
        elif {ls, lt} == {2, 4}:  # object under a room directly
            obj, room = (s, t) if ls == 2 else (t, s)
            if by_raw.get(obj) in objects:
                objects[by_raw[obj]].parent = room
                out.rooms_of_places[room] = by_raw[room]
    return out


def _to_fragment(graph: _Graph, source: str, label_names: Mapping[int, str] | None, map_id: str, session: str) -> Fragment:
    names = {**graph.labelspace, **dict(label_names or {})}
    nodes, symbol_to_id = [], {}
    for o in graph.objects:
        saved = o.metadata.get("sgalign") if isinstance(o.metadata.get("sgalign"), dict) else {}
        node_id = str(saved.get("id") or o.symbol)
        symbol_to_id[o.symbol] = node_id
        attrs = {"name": o.name, "position": ",".join(f"{v:.6g}" for v in o.position)}
        if o.semantic_label is not None:
            attrs["semantic_label"] = str(o.semantic_label)
        if o.color is not None:
            attrs["rgb"] = ",".join(str(c) for c in o.color)
        if o.parent is not None and o.parent in graph.rooms_of_places:
            attrs["room"] = graph.rooms_of_places[o.parent]
        if "attributes" in saved:
            attrs = {str(k): str(v) for k, v in dict(saved["attributes"]).items()}
        label = saved.get("label") if "label" in saved else (
            names.get(o.semantic_label, str(o.semantic_label)) if o.semantic_label is not None else None)
        box = o.box if o.box is not None else Box(center=o.position, size=np.zeros(3))
        nodes.append(Node(id=node_id, box=box, label=label, caption=saved.get("caption"),
                          referrals=tuple(saved.get("referrals") or ()), attributes=attrs))
    edges = []
    for s, t, meta in graph.edges:
        if "sgalign_relations" in meta:
            edges.extend(Edge(source=str(a), target=str(b), relation=str(r)) for a, b, r in meta["sgalign_relations"])
        else:
            edges.append(Edge(source=symbol_to_id[s], target=symbol_to_id[t], relation=OBJECT_RELATION))
    saved = graph.metadata.get("sgalign") if isinstance(graph.metadata.get("sgalign"), dict) else {}
    if "attributes" in saved:  # a file this module exported: its fragment attributes, exactly
        attrs = {str(k): str(v) for k, v in dict(saved["attributes"]).items()}
    else:
        attrs = {"dataset": "spark-dsg", "source_file": source, "reader": graph.reader}
        attrs.update({k: str(graph.counts.get(k, 0)) for k in ("places", "rooms", "buildings", "agents")})
    return Fragment(nodes=tuple(nodes), edges=tuple(edges), map_id=map_id or str(saved.get("map_id", "")),
                    session=session or str(saved.get("session", "")), key=str(saved.get("key", "")),
                    frame=str(saved.get("frame", "")) or "world", attributes=attrs)


def load_spark_dsg(path: str | os.PathLike, *, label_names: Mapping[int, str] | None = None,
                   use_package: bool | None = None, map_id: str = "", session: str = "") -> Fragment:
    """A spark_dsg / Hydra DSG JSON -> a fragment of its object layer (see the module doc).

    ``label_names`` maps semantic label numbers to names (over the file's own labelspace).
    ``use_package``: True = the spark_dsg package (raises ImportError without it), False = the
    plain-JSON reader, None = the package when it is installed. The fragment attribute
    ``reader`` says which one read the file (files written by :func:`export_spark_dsg` get their
    own fragment attributes back instead).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(2, "no such file", str(path))
    if use_package is None:
        try:
            import spark_dsg  # noqa: F401
            use_package = True
        except ImportError:
            use_package = False
    if use_package:
        try:
            graph = _read_with_package(path)
        except (RuntimeError, ValueError) as e:  # the package refuses the file: say so in one line
            raise ValidationError(str(path), f"spark_dsg cannot read it: {e}") from None
    else:
        graph = _read_json(path)
    return _to_fragment(graph, path.name, label_names, map_id, session)


def _node_color(node: Node) -> np.ndarray | None:
    if node.attributes.get("rgb"):
        try:
            return np.array([int(v) for v in node.attributes["rgb"].split(",")[:3]], dtype=np.uint8)
        except ValueError:
            return None
    if node.colors is not None:
        return np.round(node.colors.astype(np.float64).mean(axis=0)).astype(np.uint8)
    return None


def _semantic_labels(fragment: Fragment) -> dict[str, int]:
    """label -> semantic label number: the numbers a spark_dsg import kept when they are
    consistent, else the sorted distinct labels numbered from 0."""
    kept: dict[str, int] = {}
    for n in fragment.nodes:
        if n.label is None:
            continue
        value = n.attributes.get("semantic_label", "")
        if not value.isdigit() or kept.get(n.label, int(value)) != int(value):
            kept = {}
            break
        kept[n.label] = int(value)
    if kept and len(set(kept.values())) == len(kept):
        return kept
    return {label: i for i, label in enumerate(sorted({n.label for n in fragment.nodes if n.label is not None}))}


def export_spark_dsg(fragment: Fragment, path: str | os.PathLike) -> Path:
    """Write ``fragment`` as a spark_dsg JSON (current layout) that ``DynamicSceneGraph.load``
    reads back; needs the ``spark_dsg`` package. Every node needs a position (a box, points or a
    mesh). Object ``i`` gets the symbol ``O(i)``; see the module doc for what goes into metadata."""
    import spark_dsg as dsg  # optional client extra

    path = Path(path)
    if path.suffix != ".json":
        raise ValidationError(str(path), "a spark_dsg JSON export needs a .json file name")
    labels = _semantic_labels(fragment)
    g = dsg.DynamicSceneGraph()
    symbols: dict[str, object] = {}
    for i, node in enumerate(fragment.nodes):
        centre = node_centroid(node)
        if centre is None:
            raise ValidationError(f'nodes["{node.id}"]', "has no position (needs a box, points or a mesh) for spark_dsg export")
        box = node.box if node.box is not None else (Box.from_points(node.points) if node.points is not None else
                                                      Box.from_points(node.mesh.vertices))
        a = dsg.ObjectNodeAttributes()
        a.position = np.asarray(centre, np.float64)
        a.bounding_box = dsg.BoundingBox(box.size.astype(np.float32), box.center.astype(np.float32), float(box.yaw))
        a.name = node.id
        if node.label is not None:
            a.semantic_label = labels[node.label]
        color = _node_color(node)
        if color is not None:
            a.color = color
        saved: dict[str, object] = {"id": node.id, "attributes": dict(node.attributes)}
        if node.label is not None:
            saved["label"] = node.label
        if node.caption is not None:
            saved["caption"] = node.caption
        if node.referrals:
            saved["referrals"] = list(node.referrals)
        a.metadata.set({"sgalign": saved})
        symbols[node.id] = dsg.NodeSymbol("O", i)
        g.add_node(dsg.DsgLayers.OBJECTS, symbols[node.id], a)
    # spark_dsg edges are undirected and one per pair: group the directed relations by pair
    pairs: dict[tuple[str, str], list[list[str]]] = {}
    order = {n.id: i for i, n in enumerate(fragment.nodes)}
    for e in fragment.edges:
        key = tuple(sorted((e.source, e.target), key=order.__getitem__))
        pairs.setdefault(key, []).append([e.source, e.target, e.relation])  # type: ignore[arg-type]
    for (a_id, b_id), relations in pairs.items():
        info = dsg.EdgeAttributes()
        info.metadata.set({"sgalign_relations": relations})
        g.insert_edge(symbols[a_id], symbols[b_id], info)
    g.metadata.set({"sgalign": {"map_id": fragment.map_id, "session": fragment.session, "key": fragment.key,
                                "frame": fragment.frame, "attributes": dict(fragment.attributes)}})
    g.set_labelspace(dsg.Labelspace({v: k for k, v in labels.items()}), 2, 0)  # after: set() replaces metadata
    tmp = path.with_name(f".{path.stem}.tmp.json")  # spark_dsg picks the encoding by extension
    g.save(str(tmp), include_mesh=False)
    os.replace(tmp, path)
    return path
