"""Exports of a map's unified graph: JSON, spark_dsg JSON, PLY of fused points, a top-down PNG.

Every function takes the domain :class:`~sgalign_server.matching.merge.UnifiedGraph` (map frame,
metres) and writes one file; nothing here talks to the store or the network. The PNG is meant to
be read at a glance: fused points in grey, each object's box coloured by cluster (objects merged
from several fragments drawn thick and labelled with their member count), edges as thin lines, and
each fragment's outline (the convex hull of its objects in the map frame) dashed in its session's
colour. Large footprints (floors) are outlines only, so they hide nothing.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Mapping

import numpy as np

from sgalign_client.fragment import Edge, Fragment, Node
from sgalign_server.matching.merge import FusedNode, UnifiedGraph

FORMATS = ("json", "spark-dsg", "ply", "png")
#: Boxes with a larger footprint (m^2) are drawn as thin outlines, unlabelled, so they hide nothing.
LARGE_FOOTPRINT_M2 = 2.0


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


def cluster_colours(n: int) -> np.ndarray:
    """uint8 (n, 3) distinct colours (golden-angle hues), the same for the same cluster id."""
    import colorsys

    hues = (np.arange(n) * 0.618033988749895) % 1.0
    rgb = np.array([colorsys.hsv_to_rgb(h, 0.75, 0.9) for h in hues], dtype=np.float64).reshape(-1, 3)
    return np.round(rgb * 255).astype(np.uint8)


def write_ply(graph: UnifiedGraph, path: str | os.PathLike) -> Path:
    """Binary PLY of every fused point, coloured by node (cluster), with the node id per vertex."""
    from plyfile import PlyData, PlyElement

    colours = cluster_colours(max(len(graph.nodes), 1))
    chunks = [(n.points, n.id) for n in graph.nodes if n.points is not None and len(n.points)]
    total = sum(len(p) for p, _ in chunks)
    vertex = np.zeros(total, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"),
                                    ("blue", "u1"), ("node", "i4")])
    at = 0
    for pts, nid in chunks:
        sl = slice(at, at + len(pts))
        vertex["x"][sl], vertex["y"][sl], vertex["z"][sl] = pts[:, 0], pts[:, 1], pts[:, 2]
        vertex["red"][sl], vertex["green"][sl], vertex["blue"][sl] = colours[nid]
        vertex["node"][sl] = nid
        at += len(pts)
    path = Path(path)
    PlyData([PlyElement.describe(vertex, "vertex")], byte_order="<").write(str(path))
    return path


def write_png(graph: UnifiedGraph, path: str | os.PathLike, *, fragments: Mapping[str, Fragment] | None = None,
              poses: Mapping[str, np.ndarray] | None = None, sessions: Mapping[str, str] | None = None,
              title: str = "", dpi: int = 110) -> Path:
    """Top-down map (x right, y up, metres) of component 0 (the map frame)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon
    from scipy.spatial import ConvexHull, QhullError

    from sgalign_client.geometry import apply

    nodes = [n for n in graph.nodes if n.component == 0]
    fig, ax = plt.subplots(figsize=(9, 9))
    pts = [n.points for n in nodes if n.points is not None and len(n.points)]
    if pts:
        allp = np.concatenate(pts)
        step = max(1, len(allp) // 60000)
        ax.scatter(allp[::step, 0], allp[::step, 1], s=0.3, c="0.6", linewidths=0, zorder=1)
    colours = cluster_colours(max(len(graph.nodes), 1)) / 255.0
    centre = {}
    for n in nodes:
        if n.box is None:
            continue
        corners = n.box.corners()[[0, 2, 6, 4], :2]  # the footprint, counter-clockwise
        merged = len(n.members) > 1
        large = float(n.box.size[0] * n.box.size[1]) > LARGE_FOOTPRINT_M2  # floors, rugs: outline only
        ax.add_patch(Polygon(corners, closed=True, fill=merged and not large, alpha=0.45 if merged else 1.0,
                             facecolor=colours[n.id], edgecolor=colours[n.id],
                             lw=0.8 if large else (2.2 if merged else 0.9), zorder=2 if large else 3))
        centre[n.id] = n.box.center[:2]
        if merged and not large:
            ax.text(*n.box.center[:2], f"{n.label or ''} x{len(n.members)}", fontsize=6, ha="center", va="center",
                    zorder=5)
    for e in graph.edges:
        if e.source in centre and e.target in centre:
            a, b = centre[e.source], centre[e.target]
            ax.plot([a[0], b[0]], [a[1], b[1]], color="0.35", lw=0.4, alpha=0.5, zorder=2)
    if fragments is not None and poses is not None:
        session_list = sorted({(sessions or {}).get(k, k) for k in fragments})
        cmap = plt.get_cmap("tab10")
        drawn = set()
        for k in sorted(fragments):
            if k not in poses:
                continue
            xy = [apply(np.asarray(poses[k]), b.corners())[:, :2] for nd in fragments[k].nodes
                  if (b := nd.box) is not None]
            xy += [apply(np.asarray(poses[k]), nd.points)[:, :2] for nd in fragments[k].nodes
                   if nd.box is None and nd.points is not None]
            if not xy:
                continue
            xy = np.concatenate(xy)
            try:
                hull = xy[ConvexHull(xy).vertices]
            except QhullError:
                continue
            s = (sessions or {}).get(k, k)
            colour = cmap(session_list.index(s) % 10)
            ax.add_patch(Polygon(hull, closed=True, fill=False, ls="--", lw=1.6, edgecolor=colour, zorder=4,
                                 label=None if s in drawn else f"session {s}"))
            drawn.add(s)
        if drawn:
            ax.legend(loc="upper right", fontsize=8)
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("x (m, map frame)")
    ax.set_ylabel("y (m)")
    merged = sum(1 for n in nodes if len(n.members) > 1)
    ax.set_title(title or f"unified map: {len(nodes)} objects ({merged} merged across fragments), {len(graph.edges)} edges")
    ax.grid(True, lw=0.3, alpha=0.5)
    path = Path(path)
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return path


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
