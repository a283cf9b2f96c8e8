"""Clusters of nodes across the fragments of a map, and the fused global graph (issue 5, "Merging").

Input: the fragments (by a name), their poses (:mod:`sgalign_server.matching.poses`) and the
verified node matches between pairs of them (:mod:`sgalign_server.matching.verify`).

Clustering is union-find over the verified matches with one rule: a cluster holds at most one node
per fragment. Matches are applied strongest first (similarity, then names), and a match whose two
clusters already hold nodes of a common fragment is refused, so an ambiguous link is resolved by
similarity and two objects of one fragment are never merged. The result depends only on the set
of fragments and matches, never on the order they arrived in.

A fused node carries its members' points in the map frame (voxel-downsampled), the mesh of the
member with the most faces, the members' captions and referrals de-duplicated, the box recomputed
(the union of the members' boxes in the frame of the largest one: cropped views of one object add
up to the whole), the label by vote, and its provenance (member fragment nodes with the mean
similarity of their verified matches inside the cluster). Edges are mapped onto clusters and
de-duplicated with every relation name kept; unmatched nodes keep their own edges.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from sgalign_client.fragment import Box, Fragment, Mesh, Node
from sgalign_client.geometry import apply, transform_box


@dataclass(frozen=True, order=True)
class NodeRef:
    """A node of a map: its fragment's name and the node's index in that fragment."""

    fragment: str
    index: int


@dataclass(frozen=True)
class NodeLink:
    """A verified match between nodes of two different fragments."""

    a: NodeRef
    b: NodeRef
    similarity: float


@dataclass(frozen=True)
class Member:
    """A cluster member: ``similarity`` is the mean of its verified matches inside the cluster (1 alone)."""

    fragment: str
    index: int
    node_id: str
    similarity: float


@dataclass(frozen=True)
class FusedNode:
    """One object of the global graph.

    ``points`` float32 (K, 3) and ``colors`` uint8 (K, 3) or None are in the map frame (or the
    frame of the component's anchor, ``component`` > 0); ``box`` likewise.
    """

    id: int
    members: tuple[Member, ...]
    component: int
    label: str | None
    captions: tuple[str, ...]
    referrals: tuple[str, ...]
    box: Box | None
    points: np.ndarray | None
    colors: np.ndarray | None
    mesh: Mesh | None


@dataclass(frozen=True)
class FusedEdge:
    source: int
    target: int
    relations: tuple[str, ...]


@dataclass(frozen=True)
class UnifiedGraph:
    """The fused graph: nodes sorted by id (ids 0..N-1 in the order of each cluster's smallest
    member), edges sorted by (source, target)."""

    nodes: tuple[FusedNode, ...]
    edges: tuple[FusedEdge, ...]

    def node_of(self, fragment: str, index: int) -> FusedNode:
        for n in self.nodes:
            if any(m.fragment == fragment and m.index == index for m in n.members):
                return n
        raise KeyError((fragment, index))


def cluster_nodes(sizes: Mapping[str, int], links: Sequence[NodeLink]) -> list[tuple[NodeRef, ...]]:
    """Clusters of every node of the fragments ``sizes`` (name -> node count), each a sorted tuple
    of :class:`NodeRef`, at most one per fragment; the list is sorted by each cluster's first member.

    Links naming unknown fragments or indices, or joining a fragment to itself, are ignored.
    Nodes are numbered in :class:`NodeRef` order (fragment name, index), so the integer union-find
    below applies the links in exactly the order (similarity, then the smaller and the larger node)
    that decides which of two conflicting links wins."""
    names = sorted(sizes)
    fid = {name: k for k, name in enumerate(names)}
    offsets = np.concatenate([[0], np.cumsum([int(sizes[n]) for n in names])]).astype(np.int64)
    total = int(offsets[-1])
    rows = []
    for lk in links:
        fa, fb = fid.get(lk.a.fragment), fid.get(lk.b.fragment)
        if fa is None or fb is None or fa == fb:
            continue
        if not (0 <= lk.a.index < sizes[lk.a.fragment] and 0 <= lk.b.index < sizes[lk.b.fragment]):
            continue
        a, b = int(offsets[fa]) + lk.a.index, int(offsets[fb]) + lk.b.index
        rows.append((-lk.similarity, min(a, b), max(a, b)))
    rows.sort()
    frag_of = np.repeat(np.arange(len(names)), np.diff(offsets)).tolist()
    parent = list(range(total))
    frags: dict[int, set[int]] = {}

    def find(x: int) -> int:
        root = x
        while parent[root] != root:
            root = parent[root]
        while parent[x] != root:
            parent[x], x = root, parent[x]
        return root

    for _, a, b in rows:
        ra, rb = find(a), find(b)
        if ra == rb:
            continue
        sa = frags.get(ra) or {frag_of[ra]}
        sb = frags.get(rb) or {frag_of[rb]}
        if sa & sb:
            continue  # would put two nodes of one fragment in one cluster
        keep, gone = (ra, rb) if ra < rb else (rb, ra)
        parent[gone] = keep
        frags[keep] = sa | sb
        frags.pop(gone, None)
    groups: dict[int, list[int]] = {}
    for x in range(total):
        groups.setdefault(find(x), []).append(x)  # ascending within each group, groups by first member
    refs = [NodeRef(names[frag_of[x]], x - int(offsets[frag_of[x]])) for x in range(total)]
    return [tuple(refs[x] for x in g) for g in groups.values()]


def voxel_downsample(points: np.ndarray, colors: np.ndarray | None, voxel: float) -> tuple[np.ndarray, np.ndarray | None]:
    """Mean point (and colour) per occupied voxel, voxels in lexicographic order: float32 (K, 3), uint8 (K, 3)."""
    p = np.asarray(points, dtype=np.float64)
    keys = np.floor(p / voxel).astype(np.int64)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    counts = np.bincount(inverse, minlength=len(uniq)).astype(np.float64)[:, None]
    out = np.zeros((len(uniq), 3))
    np.add.at(out, inverse, p)
    out_c = None
    if colors is not None:
        c = np.zeros((len(uniq), 3))
        np.add.at(c, inverse, np.asarray(colors, dtype=np.float64))
        out_c = np.clip(np.round(c / counts), 0, 255).astype(np.uint8)
    return (out / counts).astype(np.float32), out_c


def _union_box(boxes: Sequence[Box]) -> Box:
    """The gravity-aligned box, in the yaw of the largest of ``boxes``, holding all their corners."""
    big = max(boxes, key=lambda b: (float(np.prod(b.size[:2])), float(b.size[2])))
    c, s = math.cos(big.yaw), math.sin(big.yaw)
    to_local = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    corners = np.concatenate([b.corners() for b in boxes]) @ to_local.T
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    mid = (lo + hi) / 2.0
    return Box(center=to_local.T @ mid, size=hi - lo, yaw=big.yaw)


def _dedup(texts: Sequence[str]) -> tuple[str, ...]:
    seen, out = set(), []
    for t in texts:
        key = " ".join(t.lower().split())
        if key not in seen:
            seen.add(key)
            out.append(t)
    return tuple(out)


def _vote(labels: Sequence[str | None]) -> str | None:
    counts = Counter(x for x in labels if x)
    if not counts:
        return None
    return min(counts, key=lambda x: (-counts[x], x))


def fuse_cluster(nodes: Sequence[tuple[NodeRef, Node, np.ndarray]], similarity: Mapping[NodeRef, float],
                 node_id: int, component: int, voxel: float = 0.02, geometry: bool = True) -> FusedNode:
    """One fused node from its members (ref, node, ``T_frame_from_fragment`` (4, 4)), sorted by
    ref; ``geometry=False`` leaves out points and meshes."""
    members = tuple(Member(r.fragment, r.index, n.id, float(similarity.get(r, 1.0))) for r, n, _ in nodes)
    pts, cols = [], []
    with_colors = all(n.colors is not None for _, n, _ in nodes if n.points is not None)
    for _, n, T in nodes:
        if geometry and n.points is not None:
            pts.append(apply(T, n.points))
            if with_colors:
                cols.append(n.colors)
    points = colors = None
    if pts:
        points, colors = voxel_downsample(np.concatenate(pts), np.concatenate(cols) if with_colors else None, voxel)
    meshed = [(r, n, T) for r, n, T in nodes if geometry and n.mesh is not None]
    mesh = None
    if meshed:
        _, n, T = max(meshed, key=lambda x: len(x[1].mesh.faces))  # ties: the first member
        mesh = Mesh(vertices=apply(T, n.mesh.vertices), faces=n.mesh.faces)
    boxes = [transform_box(T, n.box) for _, n, T in nodes if n.box is not None]
    if boxes:
        box = _union_box(boxes)
    elif points is not None:
        box = Box.from_points(points)
    else:  # no box and no points fused: the box of the members' points, if any
        raw = [apply(T, n.points) for _, n, T in nodes if n.points is not None]
        box = Box.from_points(np.concatenate(raw)) if raw else None
    return FusedNode(
        id=node_id, members=members, component=component, label=_vote([n.label for _, n, _ in nodes]),
        captions=_dedup([n.caption for _, n, _ in nodes if n.caption]),
        referrals=_dedup([r for _, n, _ in nodes for r in n.referrals]),
        box=box, points=points, colors=colors, mesh=mesh,
    )


def build_unified_graph(fragments: Mapping[str, Fragment], poses: Mapping[str, np.ndarray],
                        components: Mapping[str, int], links: Sequence[NodeLink], *, voxel: float = 0.02,
                        fuse_geometry: bool = True) -> UnifiedGraph:
    """The fused graph of ``fragments`` placed by ``poses`` (``T_frame_from_fragment``), clustered
    by the verified ``links``. ``fuse_geometry=False`` skips points and meshes (a cheap view)."""
    clusters = cluster_nodes({k: len(f.nodes) for k, f in fragments.items()}, links)
    where: dict[NodeRef, int] = {}
    for cid, cl in enumerate(clusters):
        for r in cl:
            where[r] = cid
    sims: dict[NodeRef, list[float]] = {}
    for lk in links:
        if lk.a in where and lk.b in where and where[lk.a] == where[lk.b] and lk.a.fragment != lk.b.fragment:
            sims.setdefault(lk.a, []).append(lk.similarity)
            sims.setdefault(lk.b, []).append(lk.similarity)
    mean_sim = {r: float(np.mean(v)) for r, v in sims.items()}
    nodes = []
    for cid, cl in enumerate(clusters):
        members = [(r, fragments[r.fragment].nodes[r.index], np.asarray(poses[r.fragment])) for r in cl]
        nodes.append(fuse_cluster(members, mean_sim, cid, int(components[cl[0].fragment]), voxel, fuse_geometry))
    grouped: dict[tuple[int, int], set[str]] = {}
    for name in sorted(fragments):
        frag = fragments[name]
        index = {n.id: i for i, n in enumerate(frag.nodes)}
        for e in frag.edges:
            s, t = where[NodeRef(name, index[e.source])], where[NodeRef(name, index[e.target])]
            if s != t:
                grouped.setdefault((s, t), set()).add(e.relation)
    edges = tuple(FusedEdge(s, t, tuple(sorted(rel))) for (s, t), rel in sorted(grouped.items()))
    return UnifiedGraph(tuple(nodes), edges)
