"""Exports of a map's unified graph: JSON, spark_dsg JSON, PLY of fused points, a top-down PNG.

Every function takes the domain :class:`~sgalign_server.matching.merge.UnifiedGraph` (map frame,
metres) and writes one file; nothing here talks to the store or the network. The pictures are
drawn by :mod:`sgalign_client.map_picture`, which ``sgalign graph`` uses too.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Mapping

import numpy as np

from sgalign_client import map_picture
from sgalign_client.fragment import Edge, Fragment, Node
from sgalign_client.geometry import apply
from sgalign_client.map_picture import MapEdge, MapNode, footprint
from sgalign_server.matching.merge import FusedNode, UnifiedGraph

FORMATS = ("json", "spark-dsg", "ply", "png")


def _node_id(n: FusedNode) -> str:
    return f"c{n.id}"


def graph_to_dict(graph: UnifiedGraph, poses: Mapping[str, np.ndarray] | None = None) -> dict:
    """A JSON-ready dict: nodes (label, captions, referrals, box, point count, members) and edges."""
    nodes = []
    for n in graph.nodes:
        nodes.append({
            "id": _node_id(n), "component": n.component, "label": n.label, "captions": list(n.captions),
            "referrals": list(n.referrals),
            "box": None if n.box is None else {"center": n.box.center.tolist(), "size": n.box.size.tolist(),
                                               "yaw": n.box.yaw},
            "points": 0 if n.points is None else int(len(n.points)),
            "mesh_faces": 0 if n.mesh is None else int(len(n.mesh.faces)),
            "members": [{"fragment": m.fragment, "node": m.node_id, "similarity": round(m.similarity, 4)}
                        for m in n.members],
        })
    edges = [{"source": f"c{e.source}", "target": f"c{e.target}", "relations": list(e.relations)} for e in graph.edges]
    out = {"nodes": nodes, "edges": edges}
    if poses is not None:
        out["poses"] = {k: np.asarray(v).tolist() for k, v in sorted(poses.items())}
    return out


def graph_to_fragment(graph: UnifiedGraph, map_id: str = "") -> Fragment:
    """The unified graph as one :class:`Fragment` in the map frame (for the spark_dsg exporter):
    captions joined, the first relation name of each edge kept per (source, target) direction."""
    nodes = []
    for n in graph.nodes:
        has_geom = n.points is not None and len(n.points) > 0
        nodes.append(Node(id=_node_id(n), points=n.points if has_geom else None,
                          colors=n.colors if has_geom else None, mesh=n.mesh,
                          caption=" ".join(n.captions) or None, referrals=n.referrals[:64], box=n.box,
                          label=n.label or (None if (has_geom or n.box is not None or n.captions) else "object"),
                          attributes={"members": str(len(n.members))}))
    nodes = [nd if nd.modalities else nd.replace(caption=nd.label or "object") for nd in nodes]
    edges = [Edge(f"c{e.source}", f"c{e.target}", e.relations[0]) for e in graph.edges]
    return Fragment(nodes=tuple(nodes), edges=tuple(edges), map_id=map_id, frame="map")


def write_json(graph: UnifiedGraph, path: str | os.PathLike, poses: Mapping[str, np.ndarray] | None = None) -> Path:
    path = Path(path)
    path.write_text(json.dumps(graph_to_dict(graph, poses), indent=1) + "\n")
    return path


def write_spark_dsg(graph: UnifiedGraph, path: str | os.PathLike, map_id: str = "") -> Path:
    from sgalign_client.io.spark_dsg import export_spark_dsg

    return export_spark_dsg(graph_to_fragment(graph, map_id), path)


def map_nodes(graph: UnifiedGraph) -> tuple[list[MapNode], list[MapEdge]]:
    """The picture's plain values of ``graph``."""
    nodes = [MapNode(n.id, n.label, n.box, len(n.members), n.component, n.points, n.colors) for n in graph.nodes]
    return nodes, [MapEdge(e.source, e.target) for e in graph.edges]


def fragment_outlines(fragments: Mapping[str, Fragment], poses: Mapping[str, np.ndarray],
                      sessions: Mapping[str, str] | None = None) -> dict[str, list[np.ndarray]]:
    """Per session, each fragment's footprint in the map frame (hull of its boxes' corners and points)."""
    out: dict[str, list[np.ndarray]] = {}
    for k in sorted(fragments):
        if k not in poses:
            continue
        T = np.asarray(poses[k])
        xy = [apply(T, n.box.corners())[:, :2] for n in fragments[k].nodes if n.box is not None]
        xy += [apply(T, n.points)[:, :2] for n in fragments[k].nodes if n.box is None and n.points is not None]
        hull = footprint(np.concatenate(xy)) if xy else None
        if hull is not None:
            out.setdefault((sessions or {}).get(k, k), []).append(hull)
    return out


def write_ply(graph: UnifiedGraph, path: str | os.PathLike) -> Path:
    """Binary PLY of every fused point, coloured by node (cluster), with the node id per vertex."""
    return map_picture.write_ply(map_nodes(graph)[0], path)


def write_png(graph: UnifiedGraph, path: str | os.PathLike, *, fragments: Mapping[str, Fragment] | None = None,
              poses: Mapping[str, np.ndarray] | None = None, sessions: Mapping[str, str] | None = None,
              title: str = "", dpi: int = 110) -> Path:
    """Top-down map of component 0 (the map frame), with each session's fragment outlines."""
    nodes, edges = map_nodes(graph)
    outlines = fragment_outlines(fragments, poses, sessions) if fragments is not None and poses is not None else None
    return map_picture.write_png(nodes, edges, path, outlines=outlines, title=title, dpi=dpi)


def write_graph(graph: UnifiedGraph, path: str | os.PathLike, fmt: str, **png_kwargs) -> Path:
    """Write ``graph`` in ``fmt`` (one of :data:`FORMATS`)."""
    if fmt == "json":
        return write_json(graph, path, png_kwargs.get("poses"))
    if fmt == "spark-dsg":
        return write_spark_dsg(graph, path)
    if fmt == "ply":
        return write_ply(graph, path)
    if fmt == "png":
        return write_png(graph, path, **png_kwargs)
    raise ValueError(f"--format: unknown {fmt!r}; choose from {', '.join(FORMATS)}")
