"""One map's merge state, updated fragment by fragment (issue 5: poses, clusters, the unified graph).

:class:`MapState` holds a map's fragments (with their node embeddings), the verified links between
them, and derives from those the poses (:func:`~sgalign_server.matching.poses.solve_poses`) and the
clusters (:func:`~sgalign_server.matching.merge.cluster_nodes`). It is pure domain: no store, no
lock; the service keeps one per map behind a per-map lock and rebuilds it from the store on start.

Order independence: a new fragment is verified against every stored fragment whose symmetric
alignment score (the larger of the two directions) reaches ``candidate_score`` (capped at
``max_candidates``, best first), and each pair is always verified in one direction, from the
fragment with the smaller ``order_key`` (a content-derived key) to the other. So the set of links,
and with it the clusters, does not depend on the upload order while a fragment has fewer than
``max_links`` links to make; only the map frame does (the first fragment anchors it).

Links enough: once an upload has made ``max_links`` links (2) it verifies no more candidates in
the pieces of the map (pose components, as they stood before the upload) that its links joined.
A scene revisited many times would otherwise verify ``max_candidates`` pairs per upload (the bulk
of an upload's CPU) to add loops the pose graph does not need; the candidates left are reported
with the transform the map's poses give (:attr:`Placement.posed`), which the overlap summary
checks instead of registering the pair (``verify.verify_posed``). A candidate in a piece the
upload has not joined is still verified: stopping there too left the map in two pieces or one
depending on the upload order (docs/RESULTS.md, section 0z).

A revisit verifies one pair: once a link's verified matches cover most of the smaller fragment's
placed nodes (``revisit_share``, 0.8, and at least ``revisit_min``, 6), the upload and that
fragment see one place, and the upload's other candidates in that fragment's component are
posed by the map instead (candidates in other components are still verified, up to
``max_links``). A robot that maps the same room again and again would otherwise register every
upload twice; on the merge scenarios (slabs that overlap their neighbours in part) the rule
moved the figures by a few pairs at most (docs/RESULTS.md, section 7, session 17).

The candidate scoring covers every stored fragment of the map, so an upload also learns the
fragments with the best alignment score from its side (:attr:`Placement.ranked`): the overlap
summary's list, exact over the map.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator, Sequence

import numpy as np

from sgalign_client.fragment import Box, Fragment
from sgalign_client.geometry import invert
from sgalign_server.matching.box_registration import NodeGeometry, node_geometry
from sgalign_server.matching.merge import NodeLink, NodeRef, UnifiedGraph, build_unified_graph, cluster_nodes
from sgalign_server.matching.poses import MapPoses, PoseConfig, PoseLink, solve_poses
from sgalign_server.matching.similarity import Match, l2_normalise
from sgalign_server.matching.verify import (
    MERGE_VERIFY, AssociationConfig, Verification, VerifyConfig, geometric_assignment, verify_pair,
)


@dataclass(frozen=True)
class MergeConfig:
    """Knobs of :class:`MapState`."""

    candidate_score: float = 0.4  # symmetric alignment score a stored fragment needs to be verified
    max_candidates: int = 4  # stored fragments verified per upload (best scores first)
    max_links: int | None = 2  # stop verifying an upload's candidates once it made this many links (None: all)
    # A revisit: a link whose verified matches cover at least revisit_share of the smaller fragment's
    # placed nodes, and at least revisit_min of them, places the upload in that component; its other
    # candidates there are not verified (None: off).
    revisit_share: float | None = 0.8
    revisit_min: int = 6
    voxel: float = 0.02  # metres, fused point clouds
    verify: VerifyConfig = MERGE_VERIFY  # stricter than the overlap question's (verify.py)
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
    component ``component`` (0 = the map frame), the links it made (``links``: the verifications
    that overlap) and every verification it was given (``checked``: refused ones too, so a caller
    can report them without registering the pair again)."""

    fragment: str
    pose: np.ndarray
    component: int
    in_map_frame: bool
    links: tuple[PairLink, ...]
    checked: tuple[PairLink, ...] = ()
    #: The candidates left unverified once ``MergeConfig.max_links`` links were made, which the
    #: map's poses put in this fragment's component: other fragment -> float64 (4, 4)
    #: ``T_other_from_fragment`` from those poses (the overlap summary checks it, verify_posed).
    posed: dict[str, np.ndarray] = field(default_factory=dict)
    #: The stored fragments of best alignment score from this fragment's side, best first, as
    #: (name, score): as many as ``MapState.add`` was asked for (the overlap summary's candidates).
    ranked: tuple[tuple[str, float], ...] = ()


@dataclass
class _Entry:
    fragment: Fragment
    vectors: np.ndarray
    geometry: NodeGeometry
    order_key: str
    labels: tuple[str | None, ...] = ()
    outline: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (K, 3) box corners / centres
    unit: np.ndarray | None = None  # the rows of ``vectors`` at unit length (l2_normalise), made once

    def __post_init__(self) -> None:
        if self.unit is None:
            self.unit = l2_normalise(self.vectors) if self.vectors.ndim == 2 else self.vectors


def _outline(fragment: Fragment, geometry: NodeGeometry) -> np.ndarray:
    """float64 (K, 3): the box corners (else centres) of a fragment's nodes, its extent in its frame
    (a node without a box but with the box of its points: that box's corners)."""
    parts = [n.box.corners() if n.box is not None else
             Box(center=geometry.centres[i], size=2.0 * geometry.half[i], yaw=float(geometry.yaw[i])).corners()
             for i, n in enumerate(fragment.nodes) if geometry.has_box[i]]
    parts.append(geometry.centres[geometry.placed & ~geometry.has_box])
    return np.concatenate(parts) if parts else np.zeros((0, 3))


class MapState:
    """The merge state of one map (not thread-safe: the caller serialises writes)."""

    def __init__(self, config: MergeConfig = MergeConfig()):
        self.config = config
        self._entries: dict[str, _Entry] = {}  # insertion order = upload order
        self._links: dict[tuple[str, str], PairLink] = {}
        self._poses: MapPoses | None = None
        self._touched: set[str] = set()  # fragments added since self._poses was solved
        self._norm: tuple[np.ndarray, np.ndarray, int, list[str]] | None = None  # candidate scoring cache
        self._assoc: dict[tuple[str, str], tuple[np.ndarray, tuple[Match, ...]]] = {}  # (a, b) -> (T, matches)
        self._cluster_cache: dict[str, tuple[tuple, list]] = {}  # component anchor -> (signature, clusters)
        self._graphs: dict[bool, UnifiedGraph] = {}  # fuse_geometry -> the graph, until the next write

    # -- writes -------------------------------------------------------------------------------
    def add(self, name: str, fragment: Fragment, vectors: np.ndarray, order_key: str | None = None,
            ranked: int = 0) -> Placement:
        """Add a fragment with its node embeddings float32 (N, D); verify it against the map.
        ``ranked``: how many stored fragments :attr:`Placement.ranked` lists."""
        entry = self._new_entry(name, fragment, vectors, order_key)
        new_links, checked = [], []
        scores = self._scores(entry)
        candidates = self._best(scores)
        # the components (before this upload) that its links joined, and those a revisit link placed it in
        needs = len(candidates) > 1 and (self.config.revisit_share is not None or self.config.max_links is not None)
        before = self.poses() if needs else None
        joined: set[int] = set()
        revisited: set[int] = set()
        for other in candidates:
            component = before.components[other] if before is not None else None
            if component in revisited:
                continue
            if self.config.max_links is not None and len(new_links) >= self.config.max_links and component in joined:
                continue  # links enough into that piece of the map; a candidate in another piece may still join it
            link = self._verify(name, entry, other)
            checked.append(link)
            if link.verification.overlaps:
                self._links[(link.source, link.reference)] = link
                new_links.append(link)
                joined.add(component)
                if self.config.revisit_share is not None and self._revisit(entry, other, link):
                    revisited.add(component)
        self._entries[name] = entry
        self._touched.add(name)  # only its component (and those its links join) need new poses
        self._graphs = {}
        placed = self.poses()
        verified = {lk.reference if lk.source == name else lk.source for lk in checked}
        posed = self._posed(name, [c for c in candidates if c not in verified], placed)
        known = verified | set(posed)
        return Placement(name, np.asarray(placed.poses[name]), placed.components[name],
                         placed.in_map_frame(name), tuple(new_links), tuple(checked), posed,
                         self._ranked(scores, ranked, known))

    def _revisit(self, entry: _Entry, other: str, link: PairLink) -> bool:
        """``link`` (of a new fragment ``entry`` with ``other``) verifies most of the smaller
        fragment's placed nodes (``MergeConfig.revisit_share``, ``revisit_min``): the two cover
        one place, so the map's poses place the new fragment against the rest of that component
        as well as another registration would."""
        smaller = min(int(entry.geometry.placed.sum()), int(self._entries[other].geometry.placed.sum()))
        n = len(link.verification.verified)
        return n >= self.config.revisit_min and n >= self.config.revisit_share * smaller

    def posed_and_ranked(self, name: str, ranked: int = 0) -> tuple[dict[str, np.ndarray], tuple[tuple[str, float], ...]]:
        """For a fragment already added (a replayed upload): what :attr:`Placement.posed` and
        :attr:`Placement.ranked` hold, as the map stands now, over the other fragments; posed:
        its candidates that it has no link with (:meth:`links_of`)."""
        linked = {lk.reference if lk.source == name else lk.source for lk in self.links_of(name)}
        scores = self._scores_of_held(name)
        others = [o for o in self._best(scores, limit=self.config.max_candidates + len(linked)) if o not in linked]
        posed = self._posed(name, others[: self.config.max_candidates], self.poses())
        return posed, self._ranked(scores, ranked, linked | set(posed))

    def links_of(self, name: str) -> list[PairLink]:
        """The links of one fragment (made at its upload or at later ones), in the order they were made."""
        return [lk for lk in self._links.values() if name in (lk.source, lk.reference)]

    @staticmethod
    def _posed(name: str, others: Sequence[str], placed: MapPoses) -> dict[str, np.ndarray]:
        out = {}
        for other in others:
            T = relative_pose(placed, name, other)
            if T is not None:
                out[other] = T
        return out

    def add_known(self, name: str, fragment: Fragment, vectors: np.ndarray, links: Sequence[PairLink],
                  order_key: str | None = None) -> None:
        """Add a fragment with the links an earlier :meth:`add` of it made (``Placement.links``,
        e.g. read back from a merge record), verifying nothing. Links to fragments not in the map
        (deleted since) are dropped, as :meth:`remove` drops them; added in the order of the
        original adds, the state is the one those adds built."""
        entry = self._new_entry(name, fragment, vectors, order_key)
        for link in links:
            if name not in (link.source, link.reference):
                raise ValueError(f"link {link.source!r} -> {link.reference!r} is not a link of {name!r}")
            other = link.reference if link.source == name else link.source
            if other in self._entries and link.verification.overlaps:
                self._links[(link.source, link.reference)] = link
        self._entries[name] = entry
        self._touched.add(name)
        self._graphs = {}

    def _new_entry(self, name: str, fragment: Fragment, vectors: np.ndarray, order_key: str | None) -> _Entry:
        if name in self._entries:
            raise ValueError(f"fragment {name!r} is already in the map")
        geometry = node_geometry(fragment)
        return _Entry(fragment, np.asarray(vectors, dtype=np.float32), geometry, order_key or name,
                      tuple(n.label for n in fragment.nodes), _outline(fragment, geometry))

    def remove(self, names: list[str] | tuple[str, ...]) -> list[PairLink]:
        """Drop fragments and their links (clusters and poses are rebuilt from what is left), then
        relink the fragments that lost a link (:meth:`_relink`); returns the links that made."""
        gone = set(names)
        lost = {f for k in self._links if set(k) & gone for f in k} - gone
        for n in gone:
            self._entries.pop(n, None)
        self._links = {k: v for k, v in self._links.items() if not (set(k) & gone)}
        self._assoc = {k: v for k, v in self._assoc.items() if not (set(k) & gone)}
        self._poses, self._touched, self._norm, self._cluster_cache, self._graphs = None, set(), None, {}, {}
        return self._relink([n for n in self._entries if n in lost])

    def _relink(self, names: Sequence[str]) -> list[PairLink]:
        """Each of ``names`` (in upload order) verifies its candidates in the other pieces of the
        map again, one link into each at most: a fragment whose links ran through a deleted one
        was posed against the rest of that piece, not verified (``max_links``, a revisit), and
        without this the deletion would leave the map cut in two where the data still join it."""
        made = []
        for name in names:
            entry = self._entries[name]
            candidates = self._best(self._scores_of_held(name))
            placed = self.poses()
            joined = {placed.components[name]}
            for other in candidates:
                if placed.components[other] in joined:
                    continue
                link = self._verify(name, entry, other)
                if link.verification.overlaps:
                    self._links[(link.source, link.reference)] = link
                    made.append(link)
                    joined.add(placed.components[other])
            if made:
                self._poses, self._cluster_cache, self._graphs = None, {}, {}
        return made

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
        """Every fragment's pose, kept up to date with the pose-graph optimisation.

        After an upload only the components it touches are solved again: the new fragment's and
        those of the fragments it was linked to (components are independent problems, so this
        equals solving the whole map); a deletion solves everything again."""
        if self._poses is not None and not self._touched:
            return self._poses
        prev, touched = self._poses, self._touched
        leaf = self._leaf_poses(prev, touched) if prev is not None and len(touched) == 1 else None
        if leaf is not None:
            self._poses = leaf
        elif prev is None:
            self._poses = solve_poses(self.fragments, self._pose_links(self._links.values()), self.config.poses)
        else:
            comps = {prev.components[f] for lk in self._links.values() for f in (lk.source, lk.reference)
                     if (lk.source in touched or lk.reference in touched) and f in prev.components}
            affected = set(touched) | {f for f, c in prev.components.items() if c in comps}
            names = [f for f in self.fragments if f in affected]
            links = [lk for lk in self._links.values() if lk.source in affected and lk.reference in affected]
            part = solve_poses(names, self._pose_links(links), self.config.poses)
            self._poses = _combine(self.fragments, prev, part, affected, len(self._links))
        self._touched = set()
        return self._poses

    def _leaf_poses(self, prev: MapPoses, touched: set[str]) -> MapPoses | None:
        """The poses :meth:`poses` would solve when the one fragment added since ``prev`` has at
        most one link, into a component whose poses were not optimised (a spanning tree): the
        others keep theirs bit for bit (the tree gains a leaf, which moves none of them) and the
        new one gets its neighbour's pose times the link, as the tree's walk computes it; no
        link: a component of its own. None where that does not hold (solve instead)."""
        (name,) = touched
        if name in prev.poses:
            return None
        links = self.links_of(name)
        if len(links) > 1:
            return None
        poses, components = dict(prev.poses), dict(prev.components)
        anchors = prev.anchors
        if links:
            (lk,) = links
            neighbour = lk.reference if lk.source == name else lk.source
            if neighbour not in prev.poses or prev.components[neighbour] in prev.optimised:
                return None
            T = np.asarray(lk.verification.registration.T, dtype=np.float64)  # T_ref_from_src
            T_neighbour_from_new = invert(T) if lk.reference == name else invert(invert(T))
            pose = prev.poses[neighbour] @ T_neighbour_from_new
            components[name] = prev.components[neighbour]
        else:
            pose = np.eye(4)
            components[name] = len(anchors)
            anchors = (*anchors, name)
        pose = pose.copy()
        pose.setflags(write=False)
        poses[name] = pose
        return MapPoses(poses, components, anchors, len(self._links) - len(prev.rejected), prev.optimised, prev.rejected)

    @staticmethod
    def _pose_links(links) -> list[PoseLink]:
        return [PoseLink(lk.source, lk.reference, np.asarray(lk.verification.registration.T),
                         max(lk.verification.evidence, 1e-3)) for lk in sorted(links, key=lambda lk: (lk.source, lk.reference))]

    def node_links(self) -> list[NodeLink]:
        """The node matches of the map: for every verified link the poses accept, the geometric
        association (:func:`~sgalign_server.matching.verify.geometric_assignment`) under the link's
        transform, seeded with its verified matches; and, with ``associate_posed_pairs``, the same
        association for every other pair of fragments of one component whose extents meet, under
        the relative pose the pose graph gives them (a link refused by the loop check, or two
        fragments that were never verified against each other)."""
        placed = self.poses()
        return [lk for members in self._components(placed) for lk in self._component_links(members, placed)]

    def _components(self, placed: MapPoses) -> list[list[str]]:
        by_comp: dict[int, list[str]] = {}
        for name in self.fragments:
            by_comp.setdefault(placed.components[name], []).append(name)
        return [by_comp[c] for c in sorted(by_comp)]

    def _component_links(self, members: list[str], placed: MapPoses) -> list[NodeLink]:
        """:meth:`node_links` of one component (kept links never leave a component)."""
        inside = set(members)
        out = []
        done: set[tuple[str, str]] = set()
        for key in sorted(k for k in self._links if k[0] in inside and k[1] in inside):
            if key in placed.rejected:
                continue
            done.add(key)
            v = self._links[key].verification
            out += self._associated(key[0], key[1], np.asarray(v.registration.T), v.verified)
        if self.config.associate_posed_pairs and len(members) > 1:
            ordered = sorted(members, key=lambda n: (self._entries[n].order_key, n))
            for i, j in self._may_meet(ordered, placed):  # row by row: the order of the full loop
                a, b = ordered[i], ordered[j]
                if (a, b) in done:
                    continue
                T = np.linalg.solve(np.asarray(placed.poses[b]), np.asarray(placed.poses[a]))
                if self._extents_meet(a, b, T):
                    out += self._associated(a, b, T, ())
        return out

    def _may_meet(self, names: list[str], placed: MapPoses) -> Iterator[tuple[int, int]]:
        """The pairs (i, j), i < j, row by row, of ``names`` whose extents can meet
        (:meth:`_extents_meet` of ``names[i]`` onto ``names[j]``), from one bound computed for a
        whole row at once, so the exact test runs only on neighbours (a map of F fragments has
        F^2 / 2 pairs and a big one meets few of them). The bound: ``a``'s outline lies within
        ``r_a`` (3-D) of its centre ``c_a``, so in ``b``'s frame its floor-plane box lies within
        ``r_a`` of ``T c_a`` along each axis, and ``b``'s box within ``h_b`` (its half diagonal) of
        ``c_b``; boxes that meet have ``|T c_a - c_b|_xy <= sqrt(2) r_a + h_b``. A pair beyond that
        (plus 1 mm for rounding) cannot pass the exact test."""
        n = len(names)
        centre, radius, half = np.zeros((n, 3)), np.full(n, -np.inf), np.zeros(n)
        R, t = np.zeros((n, 3, 3)), np.zeros((n, 3))
        for k, name in enumerate(names):
            P = np.asarray(placed.poses[name], dtype=np.float64)
            R[k], t[k] = P[:3, :3], P[:3, 3]
            pts = self._entries[name].outline
            if not len(pts):
                continue  # meets nothing
            lo, hi = pts.min(axis=0), pts.max(axis=0)
            centre[k] = (lo + hi) / 2
            radius[k] = float(np.linalg.norm(pts - centre[k], axis=1).max())
            half[k] = float(np.linalg.norm((hi - lo)[:2])) / 2
        for i in range(n - 1):
            if not np.isfinite(radius[i]):
                continue
            x = R[i] @ centre[i] + t[i]  # a's centre in the map frame ...
            local = np.einsum("kji,kj->ki", R[i + 1:], x - t[i + 1:])  # ... in every later b's frame
            gap = np.linalg.norm(local[:, :2] - centre[i + 1:, :2], axis=1)
            for j in np.nonzero(gap <= np.sqrt(2.0) * radius[i] + half[i + 1:] + 1e-3)[0]:
                yield i, i + 1 + int(j)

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
            sim = ea.unit @ eb.unit.T  # cosine_similarity of the two, each side normalised once
            matches = tuple(geometric_assignment(T, ea.geometry, eb.geometry, sim, ea.labels, eb.labels,
                                                 self.config.associate, preferred=verified))
            self._assoc[(a, b)] = (T.copy(), matches)
        return [NodeLink(NodeRef(a, m.source), NodeRef(b, m.reference), m.similarity) for m in matches]

    def clusters(self) -> list[tuple[NodeRef, ...]]:
        """:func:`~sgalign_server.matching.merge.cluster_nodes` over :meth:`node_links`, solved per
        component (node links never cross components, so this is the same partition) and kept for
        the components an upload left as they were (same fragments, links, refusals and poses)."""
        placed = self.poses()
        out: list[tuple[NodeRef, ...]] = []
        cache: dict[str, tuple[tuple, list[tuple[NodeRef, ...]]]] = {}
        for members in self._components(placed):
            inside = set(members)
            sig = (tuple(members), tuple(sorted(k for k in self._links if k[0] in inside)),
                   tuple(sorted(r for r in placed.rejected if r[0] in inside)),
                   b"".join(np.asarray(placed.poses[m], dtype=np.float64).tobytes() for m in members))
            hit = self._cluster_cache.get(members[0])
            if hit is not None and hit[0] == sig:
                groups = hit[1]
            else:
                groups = cluster_nodes({m: len(self._entries[m].fragment.nodes) for m in members},
                                       self._component_links(members, placed))
            cache[members[0]] = (sig, groups)
            out += groups
        self._cluster_cache = cache
        return sorted(out, key=lambda g: g[0])

    def unified_graph(self, fuse_geometry: bool = True) -> UnifiedGraph:
        """The fused graph (:func:`~sgalign_server.matching.merge.build_unified_graph`), kept until
        the next write: a map read again and again (robots polling it) is built once."""
        graph = self._graphs.get(fuse_geometry)
        if graph is None:
            placed = self.poses()
            graph = build_unified_graph({k: e.fragment for k, e in self._entries.items()}, placed.poses,
                                        placed.components, self.node_links(), voxel=self.config.voxel,
                                        fuse_geometry=fuse_geometry)
            self._graphs = {**self._graphs, fuse_geometry: graph}
        return graph

    # -- internals ----------------------------------------------------------------------------
    def _candidates(self, entry: _Entry, limit: int | None = None) -> list[str]:
        """The stored fragments to verify ``entry`` against: symmetric alignment score (the larger
        of the two directions, :func:`~sgalign_server.matching.metrics.alignment_score`) at least
        ``candidate_score``, best first, at most ``max_candidates`` (or ``limit``)."""
        return self._best(self._scores(entry), limit)

    def _best(self, scores: tuple[list[str], np.ndarray, np.ndarray], limit: int | None = None) -> list[str]:
        """:meth:`_candidates` from :meth:`_scores`."""
        names, sym, _ = scores
        n = self.config.max_candidates if limit is None else limit
        scored = sorted((-float(sym[i]), self._entries[names[i]].order_key, names[i]) for i in _leading(sym, n)
                        if sym[i] >= self.config.candidate_score)
        return [nm for _, _, nm in scored[:n]]

    def _ranked(self, scores: tuple[list[str], np.ndarray, np.ndarray], n: int,
                known: set[str]) -> tuple[tuple[str, float], ...]:
        """The ``n`` stored fragments of best alignment score from the new fragment's side (the
        overlap question's score), equal scores: those in ``known`` (verified or posed) first."""
        if n <= 0:
            return ()
        names, _, query = scores
        order = sorted((-float(query[i]), names[i] not in known, self._entries[names[i]].order_key, names[i])
                       for i in _leading(query, n))
        return tuple((nm, -neg) for neg, _, _, nm in order[:n])

    def _scores_of_held(self, name: str) -> tuple[list[str], np.ndarray, np.ndarray]:
        """:meth:`_scores` of a fragment the map holds, against the others."""
        names, sym, query = self._scores(self._entries[name])
        keep = [i for i, n in enumerate(names) if n != name]
        return [names[i] for i in keep], sym[keep], query[keep]

    def _scores(self, entry: _Entry) -> tuple[list[str], np.ndarray, np.ndarray]:
        """(stored fragment names, their symmetric alignment scores with ``entry`` float64 (F,),
        the scores from ``entry``'s side (F,)). All stored fragments are scored at once against one
        matrix of the map's normalised node embeddings."""
        x = entry.unit if len(entry.vectors) else entry.vectors
        stored = [(name, e) for name, e in self._entries.items() if len(e.vectors)]
        if not len(x) or not stored:
            return [], np.zeros(0), np.zeros(0)
        A, best_self, offsets = self._stored_matrix(stored)
        S = x @ A.T  # (Nx, Ntot)
        xx = x @ x.T
        np.fill_diagonal(xx, -np.inf)
        best_x = xx.max(axis=1) if len(x) > 1 else np.full(len(x), -np.inf)
        starts = offsets[:-1]
        counts = np.diff(offsets)
        to_y = np.maximum.reduceat(S, starts, axis=1)  # (Nx, F): each x node's best node of each fragment
        hits_xy = (to_y > best_x[:, None]).sum(axis=0)  # (F,)
        hits_yx = np.add.reduceat((S.max(axis=0) > best_self).astype(np.int64), starts)  # (F,)
        query = np.minimum(1.0, hits_xy / counts)
        return [name for name, _ in stored], np.maximum(query, np.minimum(1.0, hits_yx / len(x))), query

    def _stored_matrix(self, stored: list[tuple[str, _Entry]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(float32 (Ntot, D) normalised node embeddings of ``stored`` stacked, float32 (Ntot,) each
        node's best similarity to another node of its own fragment (-inf alone), int64 (F + 1,)
        offsets); extended in place as fragments arrive (rows appended to buffers that double
        when full, so an upload copies its own rows, not the map's), rebuilt after a removal."""
        names = [n for n, _ in stored]
        cache = self._norm
        if cache is None or cache[3] != names[:len(cache[3])]:
            dim = stored[0][1].vectors.shape[1]
            cache = (np.zeros((0, dim), dtype=np.float32), np.zeros(0, dtype=np.float32), 0, [])
        A_buf, best_buf, n, have = cache
        new = stored[len(have):]
        rows = n + sum(len(e.vectors) for _, e in new)
        if rows > len(A_buf):
            grown = max(rows, 2 * len(A_buf), 256)
            A_buf = np.concatenate([A_buf[:n], np.zeros((grown - n, A_buf.shape[1]), dtype=np.float32)])
            best_buf = np.concatenate([best_buf[:n], np.zeros(grown - n, dtype=np.float32)])
        for _, e in new:
            y = e.unit
            yy = y @ y.T
            np.fill_diagonal(yy, -np.inf)
            A_buf[n:n + len(y)] = y
            best_buf[n:n + len(y)] = yy.max(axis=1) if len(y) > 1 else -np.inf
            n += len(y)
        self._norm = (A_buf, best_buf, n, names)
        offsets = np.concatenate([[0], np.cumsum([len(e.vectors) for _, e in stored])]).astype(np.int64)
        return A_buf[:n], best_buf[:n], offsets

    def _verify(self, name: str, entry: _Entry, other_name: str) -> PairLink:
        other = self._entries[other_name]
        (a, ea), (b, eb) = sorted([(name, entry), (other_name, other)], key=lambda x: (x[1].order_key, x[0]))
        sim = ea.unit @ eb.unit.T  # cosine_similarity of the two, each side normalised once
        v = verify_pair(ea.fragment, eb.fragment, sim, self.config.verify, src_embeddings=ea.vectors,
                        ref_embeddings=eb.vectors, src_geometry=ea.geometry, ref_geometry=eb.geometry)
        return PairLink(a, b, v)


def _leading(scores: np.ndarray, n: int) -> np.ndarray:
    """Indices of the entries of ``scores`` (F,) that can be among the ``n`` best whatever breaks
    ties: those at least the n-th largest score (all when F <= n), so a map's candidates and
    ranking sort a few entries, not every fragment of the map."""
    if n <= 0:
        return np.zeros(0, dtype=np.int64)
    if len(scores) <= n:
        return np.arange(len(scores))
    kth = np.partition(scores, len(scores) - n)[len(scores) - n]
    return np.nonzero(scores >= kth)[0]


def _combine(fragments: list[str], prev: MapPoses, part: MapPoses, affected: set[str], n_links: int) -> MapPoses:
    """The map's poses from ``prev`` for the untouched components and ``part`` (solved over the
    ``affected`` fragments only); components renumbered by their anchors' upload order. Every
    link of the map names two of its fragments, so the links used are all but the rejected ones."""
    poses = {f: (part.poses[f] if f in affected else prev.poses[f]) for f in fragments}
    anchor_of = {}
    for f in fragments:
        anchor_of[f] = part.anchors[part.components[f]] if f in affected else prev.anchors[prev.components[f]]
    position = {f: i for i, f in enumerate(fragments)}
    anchors = tuple(sorted(set(anchor_of.values()), key=position.__getitem__))
    number = {a: i for i, a in enumerate(anchors)}
    components = {f: number[anchor_of[f]] for f in fragments}
    optimised = sorted({number[prev.anchors[c]] for c in prev.optimised if prev.anchors[c] not in affected}
                       | {number[part.anchors[c]] for c in part.optimised})
    rejected = frozenset({r for r in prev.rejected if not (set(r) & affected)} | part.rejected)
    return MapPoses(poses, components, anchors, n_links - len(rejected), tuple(optimised), rejected)


def relative_pose(poses: MapPoses, a: str, b: str) -> np.ndarray | None:
    """float64 (4, 4) ``T_b_from_a`` when both fragments share a component, else None."""
    if poses.components[a] != poses.components[b]:
        return None
    return invert(np.asarray(poses.poses[b])) @ np.asarray(poses.poses[a])
