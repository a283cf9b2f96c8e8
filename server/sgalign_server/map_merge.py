"""The service's merge state: one :class:`~sgalign_server.matching.global_map.MapState` per map.

:class:`Maps` (the use cases) calls :meth:`MapMerger.add` after each committed upload and
:meth:`MapMerger.remove` after deletions; ``GetUnifiedGraph`` reads :meth:`MapMerger.graph_pages`.

Persistence: the store is the truth, and what each merge decided is stored beside it as a merge
record (sgalign_server/merge_records.py: the links the fragment's add made, and its place in the
map's merge order), written after the merge (by the caller, when ``defer_records`` hands an
upload's record back in :class:`Merged`: the server writes them from a background thread,
merge_records.RecordWriter). A map's state is built from the store the
first time it is needed after a start: the fragments with a record valid for this model and
configuration are added with their recorded links in merge order (no verification: the state the
server held, deletions and concurrent merge orders included), then any without one (a crash
between commit and record, another model or configuration) are merged, in sequence order, and
recorded. ``serve`` builds every stored map right after it starts (:meth:`MapMerger.warm`,
``--warm-merge``). Without records (``records=None``) every fragment is merged again, which costs
one verification pass per map (about 5 s for a map of 100 30-node fragments).

Concurrency: each map has its own lock, so uploads to one map serialise their merges while other
maps proceed. Several server processes on one PostgreSQL database each hold their own state: the
caller merges under a PostgreSQL advisory lock per map (store/locks.py), and a map whose state
misses another process's write is dropped (:meth:`MapMerger.forget_stale`) and built again from
the store and its merge records (docs/OPERATIONS.md, replicas). Deletes do not wait for a map's
merges: the merger remembers every fragment deleted since it started (its own deletes and other
processes', from the change log), and an upload whose fragment was deleted after its commit and
before its merge fails with NotFound instead of merging it; a build skips fragments deleted after
its listing.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Iterator, Sequence

import numpy as np

from sgalign_client.fragment import Fragment
from sgalign_server.map_values import ClusterMember, FragmentPose, FusedEdge, FusedNode, GraphPage
from sgalign_server.matching.global_map import MapState, MergeConfig, PairLink
from sgalign_server.matching.registration import Registration
from sgalign_server.matching.similarity import Match
from sgalign_server.matching.verify import Verification
from sgalign_server.merge_records import RecordBook, encode_links
from sgalign_server.store.errors import NotFound

if TYPE_CHECKING:
    from sgalign_server.store.repository import StoredFragment

log = logging.getLogger(__name__)

#: Loads a stored fragment with its embeddings: fragment id -> (stored, fragment, float32 (N, D)).
Loader = Callable[[int], "tuple[StoredFragment, Fragment, np.ndarray]"]
#: Lists a map's stored fragments.
Lister = Callable[[str], "Sequence[StoredFragment]"]


@dataclass(frozen=True)
class Merged:
    """What :meth:`MapMerger.add` tells an upload: its pose, and the verifications the merge made
    of it against stored fragments (other fragment id -> the :class:`PairLink` as verified, from
    the fragment with the smaller order key, refused ones too, without candidate lists), so the
    service need not register those pairs again (:func:`oriented` turns one round). For a
    fragment merged before (a replayed upload): its links, as the map holds them now."""

    pose: FragmentPose
    checked: dict[int, PairLink]
    #: With ``defer_records``: the merge record still to write, (fragment id, merge order,
    #: payload) for :meth:`RecordBook.save_payload`; None when it was written (or none is kept).
    record: tuple[int, int, bytes] | None = None
    #: Candidates the merge did not verify (it had ``MergeConfig.max_links`` links) but placed in
    #: this fragment's component: other fragment id -> float64 (4, 4) ``T_other_from_this`` from
    #: the map's poses (:attr:`Placement.posed`; for a replayed upload, as the map stands now).
    posed: dict[int, np.ndarray] = dataclasses.field(default_factory=dict)
    #: The stored fragments of best alignment score from this fragment's side, best first, as
    #: (fragment id, score) (:attr:`Placement.ranked`; as many as ``add`` was asked for).
    ranked: tuple[tuple[int, float], ...] = ()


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


def _by_other(name: str, links: Sequence[PairLink]) -> dict[int, PairLink]:
    """``name``'s links by the other fragment's id, without candidate lists (the bulk of a
    verification, which nobody reads after the merge)."""
    return {int(lk.reference if lk.source == name else lk.source):
            dataclasses.replace(lk, verification=dataclasses.replace(lk.verification, candidates=())) for lk in links}


class _BuildProgress:
    """Log lines while a big map's state is built (every ``every_s`` seconds, then a summary when
    it took that long), so an operator sees a start working through it."""

    def __init__(self, map_id: str, total: int, recorded: int, every_s: float = 5.0):
        self.map_id, self.total, self.recorded, self.every_s = map_id, total, recorded, every_s
        self.count = 0
        self.t0 = self.last = time.monotonic()

    def step(self) -> None:
        self.count += 1
        now = time.monotonic()
        if now - self.last >= self.every_s:
            self.last = now
            log.info("building the merge state of map %r: %d / %d fragments (%d from merge records) in %.0f s",
                     self.map_id, self.count, self.total, min(self.count, self.recorded), now - self.t0)

    def done(self) -> None:
        took = time.monotonic() - self.t0
        if took >= self.every_s:
            log.info("merge state of map %r built: %d fragments, %d replayed from merge records, %d merged, in %.1f s",
                     self.map_id, self.total, self.recorded, self.total - self.recorded, took)


@dataclass
class _MapEntry:
    state: MapState
    lock: threading.Lock
    stored: dict[str, "StoredFragment"]  # fragment id (str) -> its store record
    next_order: int = 0  # the merge order the next merge of this map records
    replayed: int = 0  # fragments added from their merge records when the state was built
    orders: dict[str, int] = dataclasses.field(default_factory=dict)  # fragment id (str) -> its merge order


class MapMerger:
    """Per-map merge states, built lazily from the store and updated on every write."""

    def __init__(self, load: Loader, list_fragments: Lister, config: MergeConfig = MergeConfig(), *,
                 records: RecordBook | None = None, defer_records: bool = False):
        self._load, self._list, self.config = load, list_fragments, config
        self.records = records  # merge records read on build and written after every merge (None: neither)
        # An upload's record handed back in Merged.record for the caller to write instead (the merge
        # child: its writes would wait on the server's transactions; records of a build are written here)
        self.defer_records = defer_records
        self.progress_every_s = 5.0  # a map's build logs its progress this often (and a summary if it took longer)
        self._maps: dict[str, _MapEntry] = {}
        self._registry = threading.Lock()
        # Fragments deleted since this process started (ids are never reused): a delete that
        # commits between an upload's commit and its merge must not be merged after it.
        self._deleted: set[str] = set()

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
                self._build_locked(entry, map_id)
            except BaseException:
                with self._registry:
                    self._maps.pop(map_id, None)
                raise
            finally:
                entry.lock.release()
        return entry

    def _build_locked(self, entry: _MapEntry, map_id: str) -> None:
        """A map's state from the store: recorded merges replayed in merge order, then the
        fragments without a valid record merged (and recorded) in sequence order."""
        listed = sorted(self._list(map_id), key=lambda s: s.seq)
        present = {int(s.fragment_id) for s in listed}
        records = [r for r in self.records.load(map_id) if r.fragment_id in present] if self.records else []
        progress = _BuildProgress(map_id, len(listed), len(records), self.progress_every_s)
        for r in records:
            try:
                stored, fragment, vectors = self._load(r.fragment_id)
            except NotFound:  # deleted since the listing
                continue
            name = str(stored.fragment_id)
            entry.state.add_known(name, fragment, vectors, r.links, order_key=stored.content_hash)
            entry.stored[name] = stored
            entry.orders[name] = r.order
            entry.next_order = max(entry.next_order, r.order + 1)
            progress.step()
        entry.replayed = len(records)
        recorded = {r.fragment_id for r in records}
        for s in listed:
            if int(s.fragment_id) not in recorded:
                try:
                    stored, fragment, vectors = self._load(s.fragment_id)
                    self._add_locked(entry, stored, fragment, vectors)
                except NotFound:  # deleted since the listing
                    continue
                progress.step()
        progress.done()

    def _add_locked(self, entry: _MapEntry, stored: "StoredFragment", fragment: Fragment, vectors: np.ndarray,
                    defer: bool = False, ranked: int = 0) -> tuple[dict[int, PairLink], tuple[int, int, bytes] | None,
                                                                   dict[int, np.ndarray], tuple[tuple[int, float], ...]]:
        """Merge one fragment: (its verifications, :attr:`Merged.checked`; its record when ``defer``;
        :attr:`Merged.posed`; :attr:`Merged.ranked`). One merged before (a replayed upload) gives
        its links instead of its verifications, its posed candidates and ranking as the map stands now.
        Raises NotFound for a fragment deleted before its merge."""
        name = str(stored.fragment_id)
        with self._registry:
            deleted = name in self._deleted
        if deleted:
            raise NotFound(f"fragment_id: fragment {name} was deleted before it was merged")
        if name in entry.stored:
            posed, best = entry.state.posed_and_ranked(name, ranked)
            return (_by_other(name, entry.state.links_of(name)), None, {int(k): T for k, T in posed.items()},
                    tuple((int(n), sc) for n, sc in best))
        placement = entry.state.add(name, fragment, vectors, order_key=stored.content_hash, ranked=ranked)
        entry.stored[name] = stored
        record = self._record_locked(entry, stored, placement.links, defer)
        return (_by_other(name, placement.checked), record, {int(k): T for k, T in placement.posed.items()},
                tuple((int(n), sc) for n, sc in placement.ranked))

    def _record_locked(self, entry: _MapEntry, stored: "StoredFragment", links: Sequence[PairLink],
                       defer: bool) -> tuple[int, int, bytes] | None:
        """The merge record of a fragment just merged: written now, or returned when ``defer``. A
        record is a cache of decisions: a failure to write it is logged and costs only that
        fragment's verification at a start."""
        order, entry.next_order = entry.next_order, entry.next_order + 1
        entry.orders[str(stored.fragment_id)] = order
        if self.records is None:
            return None
        record = int(stored.fragment_id), order, encode_links(links)
        if defer:
            return record
        try:
            self.records.save_payload(*record)
        except Exception:  # noqa: BLE001 - a record is a cache; never fail a merge for it
            log.warning("could not write the merge record of fragment %s", stored.fragment_id, exc_info=True)
        return None

    def replayed(self, map_id: str) -> int | None:
        """How many of a loaded map's fragments were added from their merge records when its state
        was built (None when the map is not loaded)."""
        with self._registry:
            entry = self._maps.get(map_id)
        return None if entry is None else entry.replayed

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
    def add(self, stored: "StoredFragment", fragment: Fragment, vectors: np.ndarray, ranked: int = 0) -> Merged:
        """Merge a committed fragment into its map: its pose in the map (or its component's) frame,
        the verifications made on the way and the ``ranked`` best-scoring stored fragments."""
        entry = self._entry(stored.map_id)
        with entry.lock:
            checked, record, posed, best = self._add_locked(entry, stored, fragment, vectors,
                                                            defer=self.defer_records, ranked=ranked)
            return Merged(self._pose_locked(entry, str(stored.fragment_id)), checked, record, posed, best)

    def remove(self, fragment_ids: Sequence[int]) -> None:
        """Drop deleted fragments from whichever loaded map holds them (clusters rebuild on read)."""
        names = {str(int(f)) for f in fragment_ids}
        with self._registry:
            self._deleted |= names
            entries = list(self._maps.values())
        for entry in entries:
            with entry.lock:
                mine = sorted(names & set(entry.stored))
                if mine:
                    relinked = entry.state.remove(mine)
                    for n in mine:
                        entry.stored.pop(n)
                        entry.orders.pop(n, None)
                    self._rerecord_locked(entry, relinked)

    def _rerecord_locked(self, entry: _MapEntry, links: Sequence[PairLink]) -> None:
        """Rewrite the merge records that links made after a deletion belong in: each link goes
        into the record of its later fragment in merge order (replayed after the other, as an
        upload's links are), now, replacing it: an upload's own record still queued (written
        only where none exists) cannot undo it."""
        if self.records is None:
            return
        later = {max((lk.source, lk.reference), key=lambda n: entry.orders.get(n, -1)) for lk in links}
        for name in sorted(later, key=lambda n: entry.orders.get(n, -1)):
            order = entry.orders.get(name)
            if order is None:
                continue
            kept = [lk for lk in entry.state.links_of(name)
                    if entry.orders.get(lk.reference if lk.source == name else lk.source, order) < order]
            try:
                self.records.save_payload(int(name), order, encode_links(kept))
            except Exception:  # noqa: BLE001 - a record is a cache; never fail a delete for it
                log.warning("could not rewrite the merge record of fragment %s", name, exc_info=True)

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
                if kind == "delete":
                    self._deleted.add(str(int(fragment_id)))
                entry = self._maps.get(map_id)
                if entry is not None and (kind == "add") != (str(int(fragment_id)) in entry.stored):
                    stale.add(map_id)
            for map_id in stale:
                self._maps.pop(map_id, None)
        return sorted(stale)
