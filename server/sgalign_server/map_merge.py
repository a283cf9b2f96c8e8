"""The service's merge state: one :class:`~sgalign_server.matching.global_map.MapState` per map.

:class:`Maps` (the use cases) calls :meth:`MapMerger.add` after each committed upload and
:meth:`MapMerger.remove` after deletions; ``GetUnifiedGraph`` reads :meth:`MapMerger.graph_pages`.

Persistence: nothing of the merge is stored. The store is the truth; links, poses and clusters are
a deterministic function of a map's stored fragments (their content and upload order), so a map's
state is rebuilt from the store the first time it is needed after a start (fragments added in
sequence order, the first stored fragment anchoring the map frame). That costs one verification
pass per map (about 5 s for a map of 100 30-node fragments); ``serve`` runs it for every stored
map right after it starts (:meth:`MapMerger.warm`, ``--warm-merge``), so the first upload after
a restart finds it done. Storing the links would remove the pass altogether.

Concurrency: each map has its own lock, so uploads to one map serialise their merges while other
maps proceed. Several server processes on one PostgreSQL database would each hold their own state
and need a PostgreSQL advisory lock per map around the merge (``pg_advisory_xact_lock``), plus a
refresh from the store's sequence numbers; one process per database is assumed for now.
"""

from __future__ import annotations

import dataclasses
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Iterator, Sequence

import numpy as np

from sgalign_client.fragment import Fragment
from sgalign_server.map_values import ClusterMember, FragmentPose, FusedEdge, FusedNode, GraphPage
from sgalign_server.matching.global_map import MapState, MergeConfig, PairLink
from sgalign_server.matching.registration import Registration
from sgalign_server.matching.similarity import Match
from sgalign_server.matching.verify import Verification

if TYPE_CHECKING:
    from sgalign_server.store.repository import StoredFragment

#: Loads a stored fragment with its embeddings: fragment id -> (stored, fragment, float32 (N, D)).
Loader = Callable[[int], "tuple[StoredFragment, Fragment, np.ndarray]"]
#: Lists a map's stored fragments.
Lister = Callable[[str], "Sequence[StoredFragment]"]


@dataclass(frozen=True)
class Merged:
    """What :meth:`MapMerger.add` tells an upload: its pose, and the verifications the merge made
    of it against stored fragments (fragment id -> :class:`Verification` with the uploaded fragment
    as the source), so the upload's overlap summary need not register those pairs again. Empty
    when the fragment was merged before (a replayed upload)."""

    pose: FragmentPose
    checked: dict[int, Verification]


def oriented(link: PairLink, source: str, *, candidates: bool = True) -> Verification:
    """``link``'s verification with ``source`` as its source fragment: a link is verified in one
    direction (from the smaller order key); the other direction swaps the matches and inverts the
    transform (residuals, rmse and confidence are the same pairs' distances; the verdict, its
    evidence and the overlay counts are the link's). Without ``candidates`` the candidate list is
    left empty (the bulk of a verification; the overlap summary does not read it)."""
    v = link.verification
    if link.source == source:
        return v if candidates else dataclasses.replace(v, candidates=())
    if link.reference != source:
        raise ValueError(f"fragment {source!r} is not part of link {link.source!r} -> {link.reference!r}")

    def swap(matches: tuple[Match, ...]) -> tuple[Match, ...]:
        return tuple(Match(m.reference, m.source, m.similarity, m.rank) for m in matches)

    reg = v.registration
    if reg is not None:
        reg = Registration(np.linalg.inv(np.asarray(reg.T, dtype=np.float64)), reg.inliers, reg.rmse, reg.residuals,
                           reg.confidence)
    verified = tuple(sorted(swap(v.verified), key=lambda m: m.source))  # sorted by source, as verify_pair's
    return dataclasses.replace(v, candidates=swap(v.candidates) if candidates else (), verified=verified,
                               registration=reg)


@dataclass
class _MapEntry:
    state: MapState
    lock: threading.Lock
    stored: dict[str, "StoredFragment"]  # fragment id (str) -> its store record


class MapMerger:
    """Per-map merge states, built lazily from the store and updated on every write."""

    def __init__(self, load: Loader, list_fragments: Lister, config: MergeConfig = MergeConfig(), *,
                 checked_candidates: bool = True):
        self._load, self._list, self.config = load, list_fragments, config
        self.checked_candidates = checked_candidates  # Merged.checked with candidate lists (see oriented)
        self._maps: dict[str, _MapEntry] = {}
        self._registry = threading.Lock()

    def _entry(self, map_id: str) -> _MapEntry:
        with self._registry:
            entry = self._maps.get(map_id)
            if entry is None:
                entry = self._maps[map_id] = _MapEntry(MapState(self.config), threading.Lock(), {})
                entry.lock.acquire()  # built below, before anyone else may use it
                fresh = True
            else:
                fresh = False
        if fresh:
            try:
                for s in sorted(self._list(map_id), key=lambda s: s.seq):
                    stored, fragment, vectors = self._load(s.fragment_id)
                    self._add_locked(entry, stored, fragment, vectors)
            except BaseException:
                with self._registry:
                    self._maps.pop(map_id, None)
                raise
            finally:
                entry.lock.release()
        return entry

    def _add_locked(self, entry: _MapEntry, stored: "StoredFragment", fragment: Fragment,
                    vectors: np.ndarray) -> dict[int, Verification]:
        name = str(stored.fragment_id)
        if name in entry.stored:
            return {}
        placement = entry.state.add(name, fragment, vectors, order_key=stored.content_hash)
        entry.stored[name] = stored
        return {int(lk.reference if lk.source == name else lk.source): oriented(lk, name, candidates=self.checked_candidates)
                for lk in placement.checked}

    def warm(self, map_ids: Sequence[str]) -> list[str]:
        """Build the merge state of these maps now (each from the store, as on its first use);
        returns the maps built here (those already loaded are left as they are). A server warms
        its maps at start so that the first upload after a restart does not pay the rebuild."""
        built = []
        for map_id in map_ids:
            with self._registry:
                loaded = map_id in self._maps
            if not loaded:
                self._entry(map_id)
                built.append(map_id)
        return built

    def loaded_maps(self) -> list[str]:
        """Maps whose merge state is held (built)."""
        with self._registry:
            return sorted(self._maps)

    # -- writes -------------------------------------------------------------------------------
    def add(self, stored: "StoredFragment", fragment: Fragment, vectors: np.ndarray) -> Merged:
        """Merge a committed fragment into its map: its pose in the map (or its component's) frame
        and the verifications made on the way."""
        entry = self._entry(stored.map_id)
        with entry.lock:
            checked = self._add_locked(entry, stored, fragment, vectors)
            return Merged(self._pose_locked(entry, str(stored.fragment_id)), checked)

    def remove(self, fragment_ids: Sequence[int]) -> None:
        """Drop deleted fragments from whichever loaded map holds them (clusters rebuild on read)."""
        names = {str(int(f)) for f in fragment_ids}
        with self._registry:
            entries = list(self._maps.values())
        for entry in entries:
            with entry.lock:
                mine = sorted(names & set(entry.stored))
                if mine:
                    entry.state.remove(mine)
                    for n in mine:
                        entry.stored.pop(n)

    # -- reads --------------------------------------------------------------------------------
    def pose(self, stored: "StoredFragment") -> FragmentPose:
        entry = self._entry(stored.map_id)
        with entry.lock:
            return self._pose_locked(entry, str(stored.fragment_id))

    @staticmethod
    def _pose_locked(entry: _MapEntry, name: str) -> FragmentPose:
        poses = entry.state.poses()
        s = entry.stored[name]
        return FragmentPose(name, s.session, np.asarray(poses.poses[name]), int(poses.components[name]),
                            poses.in_map_frame(name))

    def graph_pages(self, map_id: str, page_size: int, include_points: bool = False) -> Iterator[GraphPage]:
        """The fused graph in pages of ``page_size`` nodes (poses on the first page); cluster id =
        the smallest store node id of its members, so ids survive restarts and upload order."""
        entry = self._entry(map_id)
        with entry.lock:
            graph = entry.state.unified_graph(fuse_geometry=include_points)
            poses = tuple(self._pose_locked(entry, n) for n in entry.state.fragments)
            stored = dict(entry.stored)
        ids = {}
        nodes = []
        for n in graph.nodes:
            members = tuple(ClusterMember(int(stored[m.fragment].node_ids[m.index]), m.node_id, m.fragment,
                                          stored[m.fragment].session, m.similarity) for m in n.members)
            cid = min(m.node_id for m in members)
            ids[n.id] = cid
            nodes.append(FusedNode(cid, n.label, " / ".join(n.captions) or None, n.box, members, n.component,
                                   n.points if include_points else None, n.colors if include_points else None))
        edges = [FusedEdge(ids[e.source], ids[e.target], e.relations) for e in graph.edges]
        total = len(nodes)
        seen: set[int] = set()
        pending = sorted(edges, key=lambda e: (e.source, e.target))
        for page, start in enumerate(range(0, max(total, 1), page_size)):
            chunk = nodes[start:start + page_size]
            seen.update(n.cluster_id for n in chunk)
            ready = [e for e in pending if e.source in seen and e.target in seen]
            pending = [e for e in pending if not (e.source in seen and e.target in seen)]
            last = start + page_size >= total
            yield GraphPage(map_id, page, last, tuple(chunk), tuple(ready), total, merged=True,
                            poses=poses if page == 0 else ())

    def forget_stale(self, changes: Sequence[tuple[str, str, int]]) -> list[str]:
        """Drop the loaded maps that committed changes ``(kind, map id, fragment id)`` left stale:
        an add of a fragment the state lacks or a delete of one it holds, i.e. a write of another
        server process on the same database (index/follower.py feeds them). A dropped map is
        rebuilt from the store on its next use. Returns the maps dropped."""
        stale: set[str] = set()
        with self._registry:
            for kind, map_id, fragment_id in changes:
                entry = self._maps.get(map_id)
                if entry is not None and (kind == "add") != (str(int(fragment_id)) in entry.stored):
                    stale.add(map_id)
            for map_id in stale:
                self._maps.pop(map_id, None)
        return sorted(stale)
