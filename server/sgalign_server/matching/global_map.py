"""One map's merge state, updated fragment by fragment (issue 5: poses, clusters, the unified graph).

:class:`MapState` holds a map's fragments (with their node embeddings), the verified links between
them, and derives from those the poses (:func:`~sgalign_server.matching.poses.solve_poses`) and the
clusters (:func:`~sgalign_server.matching.merge.cluster_nodes`). It is pure domain: no store, no
lock; the service keeps one per map behind a per-map lock and rebuilds it from the store on start.

Order independence: a new fragment is verified against every stored fragment whose symmetric
alignment score (the larger of the two directions) reaches ``candidate_score`` (capped at
``max_candidates``, best first), and each pair is always verified in one direction, from the
fragment with the smaller ``order_key`` (a content-derived key) to the other. So the set of links,
and with it the clusters, does not depend on the upload order; only the map frame does (the first
fragment anchors it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sgalign_client.fragment import Fragment
from sgalign_client.geometry import invert
from sgalign_server.matching.box_registration import NodeGeometry, node_geometry
from sgalign_server.matching.merge import NodeLink, NodeRef, UnifiedGraph, build_unified_graph, cluster_nodes
from sgalign_server.matching.metrics import alignment_score
from sgalign_server.matching.poses import MapPoses, PoseConfig, PoseLink, solve_poses
from sgalign_server.matching.similarity import cosine_similarity
from sgalign_server.matching.similarity import Match
from sgalign_server.matching.verify import (
    AssociationConfig, Verification, VerifyConfig, geometric_assignment, verify_pair,
)


@dataclass(frozen=True)
class MergeConfig:
    """Knobs of :class:`MapState`."""

    candidate_score: float = 0.4  # symmetric alignment score a stored fragment needs to be verified
    max_candidates: int = 4  # stored fragments verified per upload (best scores first)
    voxel: float = 0.02  # metres, fused point clouds
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    poses: PoseConfig = field(default_factory=PoseConfig)
    associate: AssociationConfig = field(default_factory=AssociationConfig)
    associate_posed_pairs: bool = True  # also associate fragments joined only through the pose graph


@dataclass(frozen=True)
class PairLink:
    """A verified overlap between two fragments (``source`` has the smaller order key)."""

    source: str
    reference: str
    verification: Verification


@dataclass(frozen=True)
class Placement:
    """What an upload learns: its pose ``T_frame_from_fragment`` float64 (4, 4) in the frame of
    component ``component`` (0 = the map frame), and the fragments it was verified against."""

    fragment: str
    pose: np.ndarray
    component: int
    in_map_frame: bool
    links: tuple[PairLink, ...]


@dataclass
class _Entry:
    fragment: Fragment
    vectors: np.ndarray
    geometry: NodeGeometry
    order_key: str
    labels: tuple[str | None, ...] = ()
    outline: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (K, 3) box corners / centres


def _outline(fragment: Fragment, geometry: NodeGeometry) -> np.ndarray:
    """float64 (K, 3): the box corners (else centres) of a fragment's nodes, its extent in its frame."""
    parts = [n.box.corners() for n in fragment.nodes if n.box is not None]
    parts.append(geometry.centres[geometry.placed & ~geometry.has_box])
    return np.concatenate(parts) if parts else np.zeros((0, 3))


class MapState:
    """The merge state of one map (not thread-safe: the caller serialises writes)."""

    def __init__(self, config: MergeConfig = MergeConfig()):
        self.config = config
        self._entries: dict[str, _Entry] = {}  # insertion order = upload order
        self._links: dict[tuple[str, str], PairLink] = {}
        self._poses: MapPoses | None = None
        self._assoc: dict[tuple[str, str], tuple[np.ndarray, tuple[Match, ...]]] = {}  # (a, b) -> (T, matches)

    # -- writes -------------------------------------------------------------------------------
    def add(self, name: str, fragment: Fragment, vectors: np.ndarray, order_key: str | None = None) -> Placement:
        """Add a fragment with its node embeddings float32 (N, D); verify it against the map."""
        if name in self._entries:
            raise ValueError(f"fragment {name!r} is already in the map")
        geometry = node_geometry(fragment)
        entry = _Entry(fragment, np.asarray(vectors, dtype=np.float32), geometry, order_key or name,
                       tuple(n.label for n in fragment.nodes), _outline(fragment, geometry))
        new_links = []
        for other in self._candidates(entry):
            link = self._verify(name, entry, other)
            if link is not None:
                self._links[(link.source, link.reference)] = link
                new_links.append(link)
        self._entries[name] = entry
        self._poses = None
        placed = self.poses()
        return Placement(name, np.asarray(placed.poses[name]), placed.components[name],
                         placed.in_map_frame(name), tuple(new_links))

    def remove(self, names: list[str] | tuple[str, ...]) -> None:
        """Drop fragments and their links (clusters and poses are rebuilt from what is left)."""
        gone = set(names)
        for n in gone:
            self._entries.pop(n, None)
        self._links = {k: v for k, v in self._links.items() if not (set(k) & gone)}
        self._assoc = {k: v for k, v in self._assoc.items() if not (set(k) & gone)}
        self._poses = None

    # -- reads --------------------------------------------------------------------------------
    @property
    def fragments(self) -> list[str]:
        return list(self._entries)

    @property
    def links(self) -> list[PairLink]:
        return [self._links[k] for k in sorted(self._links)]

    def fragment(self, name: str) -> Fragment:
        return self._entries[name].fragment

    def poses(self) -> MapPoses:
        """Every fragment's pose, recomputed (with the pose-graph optimisation) after a change."""
        if self._poses is None:
            pose_links = []
            for lk in self.links:
                reg = lk.verification.registration
                pose_links.append(PoseLink(lk.source, lk.reference, np.asarray(reg.T), max(lk.verification.evidence, 1e-3)))
            self._poses = solve_poses(self.fragments, pose_links, self.config.poses)
        return self._poses

    def node_links(self) -> list[NodeLink]:
        """The node matches of the map: for every verified link the poses accept, the geometric
        association (:func:`~sgalign_server.matching.verify.geometric_assignment`) under the link's
        transform, seeded with its verified matches; and, with ``associate_posed_pairs``, the same
        association for every other pair of fragments of one component whose extents meet, under
        the relative pose the pose graph gives them (a link refused by the loop check, or two
        fragments that were never verified against each other)."""
        placed = self.poses()
        out = []
        done: set[tuple[str, str]] = set()
        for lk in self.links:
            if (lk.source, lk.reference) in placed.rejected:
                continue
            done.add((lk.source, lk.reference))
            T = np.asarray(lk.verification.registration.T)
            out += self._associated(lk.source, lk.reference, T, lk.verification.verified)
        if self.config.associate_posed_pairs:
            by_comp: dict[int, list[str]] = {}
            for name in self.fragments:
                by_comp.setdefault(placed.components[name], []).append(name)
            for members in by_comp.values():
                ordered = sorted(members, key=lambda n: (self._entries[n].order_key, n))
                for i, a in enumerate(ordered):
                    for b in ordered[i + 1:]:
                        if (a, b) in done:
                            continue
                        T = np.linalg.solve(np.asarray(placed.poses[b]), np.asarray(placed.poses[a]))
                        if self._extents_meet(a, b, T):
                            out += self._associated(a, b, T, ())
        return out

    def _extents_meet(self, a: str, b: str, T: np.ndarray) -> bool:
        pa, pb = self._entries[a].outline, self._entries[b].outline
        if not len(pa) or not len(pb):
            return False
        qa = (pa @ T[:3, :3].T + T[:3, 3])[:, :2]
        lo_a, hi_a, lo_b, hi_b = qa.min(axis=0), qa.max(axis=0), pb[:, :2].min(axis=0), pb[:, :2].max(axis=0)
        return bool(np.all(lo_a <= hi_b) and np.all(lo_b <= hi_a))

    def _associated(self, a: str, b: str, T: np.ndarray, verified: tuple[Match, ...]) -> list[NodeLink]:
        cached = self._assoc.get((a, b))
        if cached is not None and np.array_equal(cached[0], T):
            matches = cached[1]
        else:
            ea, eb = self._entries[a], self._entries[b]
            sim = cosine_similarity(ea.vectors, eb.vectors)
            matches = tuple(geometric_assignment(T, ea.geometry, eb.geometry, sim, ea.labels, eb.labels,
                                                 self.config.associate, preferred=verified))
            self._assoc[(a, b)] = (T.copy(), matches)
        return [NodeLink(NodeRef(a, m.source), NodeRef(b, m.reference), m.similarity) for m in matches]

    def clusters(self) -> list[tuple[NodeRef, ...]]:
        return cluster_nodes({k: len(e.fragment.nodes) for k, e in self._entries.items()}, self.node_links())

    def unified_graph(self, fuse_geometry: bool = True) -> UnifiedGraph:
        placed = self.poses()
        return build_unified_graph({k: e.fragment for k, e in self._entries.items()}, placed.poses,
                                   placed.components, self.node_links(), voxel=self.config.voxel,
                                   fuse_geometry=fuse_geometry)

    # -- internals ----------------------------------------------------------------------------
    def _candidates(self, entry: _Entry) -> list[str]:
        scored = []
        for name, other in self._entries.items():
            if not len(entry.vectors) or not len(other.vectors):
                continue
            s = max(alignment_score(entry.vectors, other.vectors), alignment_score(other.vectors, entry.vectors))
            if s >= self.config.candidate_score:
                scored.append((-s, other.order_key, name))
        return [name for _, _, name in sorted(scored)[: self.config.max_candidates]]

    def _verify(self, name: str, entry: _Entry, other_name: str) -> PairLink | None:
        other = self._entries[other_name]
        (a, ea), (b, eb) = sorted([(name, entry), (other_name, other)], key=lambda x: (x[1].order_key, x[0]))
        sim = cosine_similarity(ea.vectors, eb.vectors)
        v = verify_pair(ea.fragment, eb.fragment, sim, self.config.verify, src_embeddings=ea.vectors,
                        ref_embeddings=eb.vectors, src_geometry=ea.geometry, ref_geometry=eb.geometry)
        return PairLink(a, b, v) if v.overlaps else None


def relative_pose(poses: MapPoses, a: str, b: str) -> np.ndarray | None:
    """float64 (4, 4) ``T_b_from_a`` when both fragments share a component, else None."""
    if poses.components[a] != poses.components[b]:
        return None
    return invert(np.asarray(poses.poses[b])) @ np.asarray(poses.poses[a])
