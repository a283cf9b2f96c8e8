"""Pictures of a map for people: a PLY of fused points coloured by object and a top-down PNG.

Drawn by the ``sgalign graph`` command (and ``make demo`` through it) from plain values
(:class:`MapNode`, :class:`MapEdge`, fragment outlines), so the client needs nothing of the
server. matplotlib and plyfile are imported only when a picture is written.

The PNG is meant to be read at a glance: fused points in grey, each object's box coloured by
cluster (objects merged from several fragments filled and labelled with their member count),
edges as thin lines, and each fragment's outline dashed in its session's colour. Large footprints
(floors) are outlines only, so they hide nothing.
"""

from __future__ import annotations

import colorsys
import os
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Mapping, Sequence

import numpy as np

from sgalign_client.fragment import Box

#: Boxes with a larger footprint (m^2) are drawn as thin outlines, unlabelled, so they hide nothing.
LARGE_FOOTPRINT_M2 = 2.0


@dataclass(frozen=True)
class MapNode:
    """One fused object in the map frame: ``points`` float32 (K, 3), ``colors`` uint8 (K, 3) or None."""

    id: int
    label: str | None
    box: Box | None
    members: int
    component: int = 0
    points: np.ndarray | None = None
    colors: np.ndarray | None = None


@dataclass(frozen=True)
class MapEdge:
    source: int
    target: int


def cluster_colours(ids: Sequence[int]) -> dict[int, np.ndarray]:
    """uint8 (3,) per id: golden-angle hues, so one id keeps its colour in every picture."""
    out = {}
    for i in ids:
        rgb = colorsys.hsv_to_rgb((int(i) * 0.618033988749895) % 1.0, 0.75, 0.9)
        out[int(i)] = np.round(np.asarray(rgb) * 255).astype(np.uint8)
    return out


def _target(path: str | os.PathLike | BinaryIO) -> Path | BinaryIO:
    """A file name as a Path; a binary stream (``sys.stdout.buffer``) as it is."""
    return path if hasattr(path, "write") else Path(path)


def write_ply(nodes: Sequence[MapNode], path: str | os.PathLike | BinaryIO) -> Path | BinaryIO:
    """Binary PLY of every fused point, coloured by node, with the node id per vertex, to a file or binary stream."""
    from plyfile import PlyData, PlyElement

    colours = cluster_colours([n.id for n in nodes])
    chunks = [(n.points, n.id) for n in nodes if n.points is not None and len(n.points)]
    vertex = np.zeros(sum(len(p) for p, _ in chunks), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"),
                                                          ("green", "u1"), ("blue", "u1"), ("node", "i4")])  # PLY has no int64
    at = 0
    for pts, nid in chunks:
        sl = slice(at, at + len(pts))
        vertex["x"][sl], vertex["y"][sl], vertex["z"][sl] = pts[:, 0], pts[:, 1], pts[:, 2]
        vertex["red"][sl], vertex["green"][sl], vertex["blue"][sl] = colours[nid]
        vertex["node"][sl] = nid
        at += len(pts)
    path = _target(path)
    PlyData([PlyElement.describe(vertex, "vertex")], byte_order="<").write(path)
    return path


def write_png(nodes: Sequence[MapNode], edges: Sequence[MapEdge], path: str | os.PathLike | BinaryIO, *,
              outlines: Mapping[str, Sequence[np.ndarray]] | None = None, title: str = "",
              dpi: int = 110) -> Path | BinaryIO:
    """Top-down map (x right, y up, metres) of component 0 (the map frame), as PNG whatever the file
    name (or to a binary stream); the title is also the PNG's Title. ``outlines`` maps a session to its
    fragments' footprints, each float (K, 2) polygon in the map frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    shown = [n for n in nodes if n.component == 0]
    fig, ax = plt.subplots(figsize=(9, 9))
    pts = [n.points for n in shown if n.points is not None and len(n.points)]
    if pts:
        allp = np.concatenate(pts)
        step = max(1, len(allp) // 60000)
        ax.scatter(allp[::step, 0], allp[::step, 1], s=0.3, c="0.6", linewidths=0, zorder=1)
    colours = {k: v / 255.0 for k, v in cluster_colours([n.id for n in shown]).items()}
    centre = {}
    for n in shown:
        if n.box is None:
            continue
        corners = n.box.corners()[[0, 2, 6, 4], :2]  # the footprint, counter-clockwise
        merged = n.members > 1
        large = float(n.box.size[0] * n.box.size[1]) > LARGE_FOOTPRINT_M2
        ax.add_patch(Polygon(corners, closed=True, fill=merged and not large, alpha=0.45 if merged else 1.0,
                             facecolor=colours[n.id], edgecolor=colours[n.id],
                             lw=0.8 if large else (2.2 if merged else 0.9), zorder=2 if large else 3))
        centre[n.id] = n.box.center[:2]
        if merged and not large:
            ax.text(*n.box.center[:2], f"{n.label or ''} x{n.members}", fontsize=6, ha="center", va="center", zorder=5)
    for e in edges:
        if e.source in centre and e.target in centre:
            a, b = centre[e.source], centre[e.target]
            ax.plot([a[0], b[0]], [a[1], b[1]], color="0.35", lw=0.4, alpha=0.5, zorder=2)
    cmap = plt.get_cmap("tab10")
    for i, session in enumerate(sorted(outlines or {})):
        for j, poly in enumerate(outlines[session]):
            ax.add_patch(Polygon(np.asarray(poly), closed=True, fill=False, ls="--", lw=1.6, edgecolor=cmap(i % 10),
                                 zorder=4, label=f"session {session}" if j == 0 else None))
    if outlines:
        ax.legend(loc="upper right", fontsize=8)
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("x (m, map frame)")
    ax.set_ylabel("y (m)")
    merged = sum(1 for n in shown if n.members > 1)
    drawn = sum(1 for e in edges if e.source in centre and e.target in centre)
    title = title or f"unified map: {len(shown)} objects ({merged} merged across fragments), {drawn} edges"
    ax.set_title(title)
    ax.grid(True, lw=0.3, alpha=0.5)
    path = _target(path)
    fig.savefig(path, format="png", dpi=dpi, bbox_inches="tight", metadata={"Title": title})
    plt.close(fig)
    return path


def _turn(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """z of (a - o) x (b - o): > 0 for a counter-clockwise turn."""
    return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))


def footprint(xy: np.ndarray) -> np.ndarray | None:
    """The convex hull, float64 (K, 2) counter-clockwise, of (N, 2) points (Andrew's monotone
    chain: numpy only, the client has no scipy); None when fewer than 3 hull points."""
    pts = np.unique(np.asarray(xy, dtype=np.float64).reshape(-1, 2), axis=0)  # sorted by x, then y
    if len(pts) < 3:
        return None

    def half(points: np.ndarray) -> list[np.ndarray]:
        chain: list[np.ndarray] = []
        for p in points:
            while len(chain) >= 2 and _turn(chain[-2], chain[-1], p) <= 0:
                chain.pop()
            chain.append(p)
        return chain

    hull = half(pts)[:-1] + half(pts[::-1])[:-1]
    return np.array(hull) if len(hull) >= 3 else None
