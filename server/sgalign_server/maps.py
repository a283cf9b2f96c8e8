"""The map service's use cases: the one place that composes encoder, store, index and matching.

Every public method of :class:`Maps` is one RPC's worth of work on domain values (no protobuf, no
gRPC here). The store is the truth; the index is brought up to date from the store's sequence
after every write, so what a reply acknowledges is committed and searchable.

Errors raised (the service edge turns them into status codes):
:class:`ValidationError` / :class:`LimitExceeded` (bad input, naming the field),
:class:`NotFound` (unknown fragment, map or session), :class:`KeyConflict` (a fragment key reused
with other content).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import logging
import os
import pickle
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Iterable, Iterator, Sequence

import numpy as np

from sgalign_client.convert import fragment_to_proto
from sgalign_client.fragment import Fragment, LimitExceeded, ValidationError
from sgalign_client.geometry import node_centroid
from sgalign_server.encoding import FragmentEncoder
from sgalign_server.matching.metrics import AlignmentQuery
from sgalign_server.matching.verify import Verification, VerifyConfig, evidence_verdict, verify_pair, verify_posed
from sgalign_server.matching.similarity import cosine_similarity, mutual_nearest_neighbours
from sgalign_server.map_merge import MapMerger, oriented
from sgalign_server.matching.global_map import PairLink
from sgalign_server.merge_records import RecordBook, RecordWriter, fingerprint
from sgalign_server.model.lru import LRU
from sgalign_server.map_values import (
    Alignment, Correspondence, GraphPage, MapsConfig, NodeMatch, OverlapScore,
    Query, QueryNodeMatches, Scope, UploadResult,
)
from sgalign_server.store.errors import DuplicateKey, NotFound
from sgalign_server.store.locks import map_lock
from sgalign_server.store.values import check_names

if TYPE_CHECKING:
    from sgalign_server.matching.registration import Registration
    from sgalign_server.store.repository import Store, StoredFragment

log = logging.getLogger(__name__)


class KeyConflict(Exception):
    """A fragment key already names a stored fragment with different content."""

    def __init__(self, existing: StoredFragment):
        self.existing = existing
        super().__init__(
            f"key {existing.key!r} of map {existing.map_id!r} already names fragment "
            f"{existing.fragment_id} with different content (hash {existing.content_hash[:12]}...)"
        )


def content_hash(fragment: Fragment) -> str:
    """Hex sha256 of the fragment's deterministic protobuf serialization."""
    return hashed(serialized(fragment))


def serialized(fragment: Fragment) -> bytes:
    """The fragment's deterministic protobuf serialization (what :func:`content_hash` hashes)."""
    return fragment_to_proto(fragment).SerializeToString(deterministic=True)


def hashed(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def packed(fragment: Fragment) -> bytes:
    """A validated fragment as the server hands it to its child processes (encoder, merge): a
    pickle of the object itself. They get the very values the server stores (the store's codec is
    lossless) for a tenth of the CPU of decoding protobuf bytes again (:func:`deserialized`), and
    one packing serves both children."""
    return pickle.dumps(fragment, protocol=pickle.HIGHEST_PROTOCOL)


def unpacked(data: bytes) -> Fragment:
    """The fragment of :func:`packed` bytes (a child process's side; they come from its parent only)."""
    fragment = pickle.loads(data)
    if not isinstance(fragment, Fragment):
        raise TypeError(f"expected a packed Fragment, got {type(fragment).__name__}")
    return fragment


def deserialized(data: bytes) -> Fragment:
    """The fragment of :func:`serialized` bytes of a fragment already validated (the server's
    child processes decode these; its limits are the store's, store/codec.py)."""
    from sgalign.v1 import fragment_pb2
    from sgalign_client.convert import fragment_from_proto
    from sgalign_server.store.codec import STORED_LIMITS

    return fragment_from_proto(fragment_pb2.Fragment.FromString(data), STORED_LIMITS)


@dataclass(frozen=True)
class _Loaded:
    """A stored fragment ready for scoring: embeddings float32 (N, D), centroids float64 (N, 3)
    with NaN rows for nodes without geometry, and each node's points (or None)."""

    stored: StoredFragment
    fragment: Fragment
    vectors: np.ndarray
    centroids: np.ndarray
    points: tuple[np.ndarray | None, ...]


def _registered_from(query: _Loaded, ref: _Loaded) -> tuple[_Loaded, _Loaded]:
    """The two stored fragments of a pair, the one it is registered from first: the smaller
    (content hash, id), as the merge orders a pair (matching/global_map.py)."""
    a, b = sorted((query, ref), key=lambda x: (x.stored.content_hash, str(x.stored.fragment_id)))
    return a, b


def _centroids(fragment: Fragment) -> np.ndarray:
    """float64 (N, 3) node positions; NaN rows for nodes without geometry (text only)."""
    rows = [node_centroid(n) for n in fragment.nodes]
    return np.stack([r if r is not None else np.full(3, np.nan) for r in rows]).reshape(-1, 3)


class Maps:
    """The use cases over one store, one index and one encoder (shared by all request threads)."""

    def __init__(self, store: Store, index, encoder: FragmentEncoder, config: MapsConfig = MapsConfig(), *,
                 upload_compute: int | None = None):
        self.store, self.index, self.encoder, self.config = store, index, encoder, config
        # The CPU-bound stages of an upload (encoder, overlap summary, merge) run at most
        # ``upload_compute`` at a time (default: one per CPU, or $SGALIGN_UPLOAD_COMPUTE). More only
        # time-slice one GIL and OpenBLAS: with 16 uploads computing at once on 2 cores the merge
        # (serial per map) stretched 2-50x and throughput fell to 0.05-1.8 fragments/s, against
        # 2.2 with 2 at a time (docs/BENCHMARKS.md, Upload). Store commits are outside it, so the
        # uploads waiting here still share transactions (group commit). An encoder or merger in a
        # child process (service/encode_process.py, merge_process.py) takes no slot while it works.
        self.upload_compute = _upload_compute(upload_compute)
        self._compute = threading.BoundedSemaphore(self.upload_compute)
        self._cache = LRU(self.config.cache_fragments)  # fragment id -> _Loaded
        # Registrations of stored fragment pairs, made once (_pair): a pair is verified from the
        # fragment with the smaller (content hash, id), as the merge does (matching/global_map.py),
        # so the merge's verification of an upload against a stored fragment is the one the
        # overlap question would make, and any registration of a pair can be kept and reused.
        # Key: (source id, reference id) in that order (ids are never reused, store/models.py).
        self._pairs = LRU(self.config.cache_pairs)
        # The transforms AlignFragments asks for where that verification made none (the score gate):
        # registered once without the gate, from the same side and under the same key as _pairs.
        self._ungated = LRU(self.config.cache_pairs)
        self._pair_verify = dataclasses.replace(config.verify, symmetric_score=True)  # the merge's gate
        self._merge_pairs_reusable = _registration_knobs(config.merge.verify) == _registration_knobs(config.verify)
        # Kept registrations answer the overlap question when its verdict is the evidence rule alone
        # (the default) or a learned verdict (which every verification of a pair carries, the
        # merge's too); with the hand-set overlay / free-space checks on, every query verifies afresh.
        v = config.verify
        self._pairs_answer = v.max_conflict_share >= 1.0 and v.max_unseen_share >= 1.0
        self.metrics = None  # the server's (service/metrics.py): merge times, where pair registrations came from
        # SQLite has one writer at a time and its busy handler polls with growing sleeps, so
        # writers of this process queue here instead (woken at once, no sleeping past the release).
        self._write_lock = threading.Lock() if getattr(store, "dialect", "") == "sqlite" else contextlib.nullcontext()
        # What each merge decided (merge_records.py): the merger (here or in a child process) hands
        # an upload's record back (Merged.record) and a background writer stores it, off the
        # upload's path; records of a map being built are written by the merger itself.
        self.merge_records = RecordBook(store, fingerprint(config.merge, encoder.version))
        self.record_writer = RecordWriter(self.merge_records)
        self.merger = MapMerger(self._merge_input, lambda map_id: self.store.list_fragments(map_id=map_id), config.merge,
                                records=self.merge_records, defer_records=True)

    @property
    def _encoder_elsewhere(self) -> bool:
        return bool(getattr(self.encoder, "out_of_process", False))

    @property
    def _merger_elsewhere(self) -> bool:
        return bool(getattr(self.merger, "out_of_process", False))

    def _merge_slot(self):  # noqa: ANN202 - a context manager
        """A compute slot for an in-process merge; none for a merge in a child (merge_process.py),
        which costs this process no CPU while it waits."""
        return contextlib.nullcontext() if self._merger_elsewhere else self._compute

    @property
    def model_version(self) -> str:
        return self.encoder.version

    # -- writes -------------------------------------------------------------------------------
    def upload(self, fragment: Fragment) -> UploadResult:
        """Store a fragment (idempotent by map and key) and score it against its map."""
        if not fragment.map_id.strip():
            raise ValidationError("map_id", "must not be empty")
        if not fragment.session.strip():
            raise ValidationError("session", "must not be empty")
        if not fragment.nodes:
            raise ValidationError("nodes", "a fragment needs at least one node")
        check_names(fragment)  # before the encode: the store refuses them too
        digest = hashed(serialized(fragment))
        data = packed(fragment) if self._encoder_elsewhere or self._merger_elsewhere else None  # for the children
        if fragment.key:
            existing = self.store.find_by_key(fragment.map_id, fragment.key)
            if existing is not None:
                try:
                    return self._replay(existing, digest)
                except NotFound:  # the original was deleted since: this upload stores it anew
                    self._forget([existing.fragment_id])
        # An encoder in child processes (service/encode_process.py) costs this process no CPU:
        # it does not take a compute slot, so a merge or summary runs here meanwhile.
        with self._compute if not self._encoder_elsewhere else contextlib.nullcontext():
            vectors = self._encode(fragment, data)
        with contextlib.ExitStack() as pending:
            # The fragment is marked as this process's, awaiting its merge, from INSIDE its store
            # transaction: a change-log reader (the follower thread, or another upload's poll
            # below) that saw it committed before the mark took it for another process's write
            # and dropped the map's merge state, to be rebuilt from scratch by the next merge.
            def mark(s: StoredFragment) -> None:
                pending.enter_context(self._merging(s.fragment_id))

            try:  # group-committed with concurrent uploads; returns once its transaction committed
                stored = self.store.add_fragment(fragment, vectors, self.model_version, digest, before_commit=mark)
            except DuplicateKey as dup:  # a concurrent upload with the same key won the race
                return self._replay(dup.existing, digest)
            self.index.sync_own(self.store, stored.seq, stored.map_id, np.asarray(stored.node_ids, dtype=np.int64),
                                vectors, self.model_version)
            loaded = _Loaded(stored, fragment, vectors, _centroids(fragment), tuple(n.points for n in fragment.nodes))
            self._remember(loaded)
            ranked = self._summary_ranked()
            try:
                with contextlib.ExitStack() as locked:
                    locked.enter_context(map_lock(self.store, stored.map_id))  # across processes
                    self._follow_other_processes()
                    merge_started = time.perf_counter()
                    if self._merger_elsewhere:  # merge_process.py
                        in_flight = self.merger.submit_add(stored, fragment, vectors, ranked, serialized=data)
                        if self.store.dialect != "postgresql":
                            # The child merges one request at a time in the order they were sent, so
                            # on an embedded store (one server process) the lock has only to order the
                            # submissions: released now, the next upload's merge queues behind this
                            # one instead of waiting for this reply to come back through the GIL.
                            # (On PostgreSQL the lock also holds off other replicas until merged.)
                            locked.close()
                        merged = in_flight.result()
                    else:
                        with self._compute:  # taken inside the map lock, never the other way round
                            merged = self.merger.add(stored, fragment, vectors, ranked)
                    if self.metrics is not None:
                        self.metrics.merge.observe(time.perf_counter() - merge_started)
            except NotFound:  # deleted (DeleteFragment, DeleteSession) between its commit and its merge
                self._forget([stored.fragment_id])
                raise
            self._keep_record(merged)
        self._keep_pairs(merged.checked.values())
        with self._compute:  # the merge's verifications of this fragment are reused, not redone
            overlaps = self._summary(loaded, merged)
        log.info("stored fragment %s (%d nodes) in map %r", stored.fragment_id, len(stored.node_ids), stored.map_id)
        return UploadResult(stored, True, overlaps, merged.pose)

    def _replay(self, existing: StoredFragment, digest: str) -> UploadResult:
        if existing.content_hash != digest:
            raise KeyConflict(existing)
        loaded = self._load(existing.fragment_id)
        # The original may be committed but not merged yet (a concurrent upload of the same key
        # between its commit and its merge): merging is idempotent, so merge it here if need be.
        with map_lock(self.store, existing.map_id):
            self._follow_other_processes()
            with self._merge_slot():
                merged = self.merger.add(existing, loaded.fragment, loaded.vectors, self._summary_ranked())
            self._keep_record(merged)
        with self._compute:
            overlaps = self._summary(loaded, merged)
        return UploadResult(existing, False, overlaps, merged.pose)

    def _keep_record(self, merged) -> None:  # noqa: ANN001 - a map_merge.Merged
        if merged.record is not None:
            self.record_writer.put(*merged.record)

    def _count_pair(self, source: str) -> None:
        """A stored pair answered from ``source``: "merge", "kept" or "registered" (the metrics')."""
        if self.metrics is not None:
            self.metrics.pairs.labels(source).inc()

    def _keep_pairs(self, links: Iterable[PairLink]) -> None:
        """Keep the merge's verifications of stored fragment pairs (``Merged.checked``) for :meth:`_pair`."""
        if self._merge_pairs_reusable:
            for lk in links:
                self._pairs.put((int(lk.source), int(lk.reference)), lk.verification)

    def _pair(self, query: _Loaded, ref: _Loaded, register: bool = True) -> Verification | None:
        """The verification of two stored fragments, from ``query``: registered once per pair, from
        the one with the smaller (content hash, id) (the merge's direction and gate, the overlap
        question's knobs), then kept; the other way round it is turned (:func:`oriented`). Its
        ``overlaps`` is not the overlap question's verdict: :meth:`_pair_verdict` is. Without
        ``register``: None when the pair was not registered yet."""
        a, b = _registered_from(query, ref)
        key = (a.stored.fragment_id, b.stored.fragment_id)
        v = self._pairs.get(key)
        if v is None and not register:
            return None
        if v is None:
            v = verify_pair(a.fragment, b.fragment, cosine_similarity(a.vectors, b.vectors), self._pair_verify,
                            src_embeddings=a.vectors, ref_embeddings=b.vectors)
            v = dataclasses.replace(v, candidates=())
            self._pairs.put(key, v)
            self._count_pair("registered")
        else:
            self._count_pair("kept")
        return v if a is query else oriented(PairLink(str(key[0]), str(key[1]), v), str(key[1]), candidates=False)

    def _ungated_registration(self, query: _Loaded, ref: _Loaded) -> Registration | None:
        """The registration of two stored fragments without the score gate (:meth:`_verify` gives no
        embeddings to it): made once per pair from the side :meth:`_pair` registers from and kept,
        so asking again, or the other way round (turned by :func:`oriented`), gives the same transform."""
        a, b = _registered_from(query, ref)
        key = (a.stored.fragment_id, b.stored.fragment_id)
        v = self._ungated.get(key)
        if v is None:
            v = dataclasses.replace(self._verify(a.fragment, a.vectors, b), candidates=())
            self._ungated.put(key, v)
            self._count_pair("registered")
        else:
            self._count_pair("kept")
        return (v if a is query else oriented(PairLink(str(key[0]), str(key[1]), v), str(key[1]))).registration

    def _pair_verdict(self, check: Verification, score: float) -> bool:
        """The overlap question's verdict on a verification made under the same registration knobs
        (:meth:`_pair`, a merge's), ``score`` the query's alignment score: the learned verdict the
        verification carries where the question has one, else the evidence rules."""
        if self.config.verify.verdict is not None:
            return bool(check.overlaps)
        return evidence_verdict(dataclasses.replace(check, alignment_score=score), self.config.verify)

    def close_records(self, timeout: float = 30.0) -> None:
        """Write the merge records still queued (at shutdown, before the store closes)."""
        self.record_writer.close(timeout)

    def _merging(self, fragment_id: int):  # noqa: ANN202 - a context manager
        watcher = getattr(self, "merge_watcher", None)
        return watcher.merging(fragment_id) if watcher is not None else contextlib.nullcontext()

    def _follow_other_processes(self) -> None:
        """Drop merge state that writes of other server processes left stale (index/follower.py)."""
        watcher = getattr(self, "merge_watcher", None)
        if watcher is not None:
            watcher.poll()

    def _summary_ranked(self) -> int:
        """How many best-scoring stored fragments an upload asks its merge for (``Merged.ranked``):
        the summary's size (the merge already puts those it verified or posed first among equal
        scores, as :meth:`_rank` does)."""
        return self.config.summary_size

    def _summary(self, loaded: _Loaded, merged) -> tuple[OverlapScore, ...]:  # noqa: ANN001 - a map_merge.Merged
        """The upload's overlap summary: the stored fragments of its map with the best alignment
        scores, as the merge ranked them over the whole map (``Merged.ranked``, exact: no index
        preselection), scored again here, then :meth:`_rank`, which takes the merge's verifications
        (``Merged.checked``), the pairs' kept ones or the transforms the map's poses give
        (``Merged.posed``) before registering anything."""
        query = AlignmentQuery(loaded.vectors)
        prepared = []
        for fid, _ in merged.ranked:
            try:
                ref = self._load(fid)
            except NotFound:  # deleted since
                continue
            prepared.append((*self._similarity(loaded.vectors, ref, None, query), ref))
        return tuple(self._rank(prepared, loaded.fragment, loaded.vectors, self.config.summary_size,
                                icp=self.config.summary_icp, known=merged.checked, register_below=False, query=loaded,
                                posed=merged.posed))

    def delete_fragment(self, fragment_id: str) -> int:
        """Delete one fragment; returns the store's sequence number of the deletion."""
        fid = parse_fragment_id(fragment_id, "fragment_id")
        with self._write_lock:
            seq = self.store.delete_fragment(fid)
        self._forget([fid])
        self.merger.remove([fid])
        self.index.sync(self.store)
        return seq

    def delete_session(self, map_id: str, session: str) -> list[str]:
        """Delete every fragment of a session; returns their ids (NotFound when there are none)."""
        _require(map_id, "map_id")
        _require(session, "session")
        with self._write_lock:
            ids = self.store.delete_session(map_id, session)
        self._forget(ids)
        self.merger.remove(ids)
        self.index.sync(self.store)
        return [str(i) for i in ids]

    # -- reads --------------------------------------------------------------------------------
    def list_maps(self):
        return self.store.list_maps()

    def list_sessions(self, map_id: str):
        _require(map_id, "map_id")
        return self.store.list_sessions(map_id)

    def list_fragments(self, map_id: str = "", session: str = "") -> list[StoredFragment]:
        if session and not map_id:
            raise ValidationError("session", "needs map_id")
        return list(self.store.list_fragments(map_id=map_id or None, session=session or None))

    def get_fragment(self, fragment_id: str) -> tuple[StoredFragment, Fragment]:
        return self.store.get_fragment(parse_fragment_id(fragment_id, "fragment_id"))

    def match_nodes(self, query: Query, scope: Scope, top_k: int = 5, min_similarity: float | None = None) -> list[QueryNodeMatches]:
        """For every query node its ``top_k`` most similar stored nodes in ``scope``."""
        if top_k < 1:
            raise ValidationError("top_k", f"must be >= 1, got {top_k}")
        if top_k > self.config.max_top_k:
            raise LimitExceeded("top_k", f"{top_k} exceeds the limit of {self.config.max_top_k}")
        keys, vectors, own = self._query(query)
        map_ids, allowed = self._resolve(scope)
        sims, ids = self._search(vectors, top_k + len(own), map_ids, allowed)
        refs = self.store.node_refs(sorted({int(i) for i in ids.reshape(-1) if i >= 0}))
        out = []
        for row, key in enumerate(keys):
            found: list[NodeMatch] = []
            for s, i in zip(sims[row], ids[row]):
                i = int(i)
                if i < 0 or i in own or i not in refs or (min_similarity is not None and s < min_similarity):
                    continue
                r = refs[i]
                found.append(NodeMatch(i, r.node_key, str(r.fragment_id), r.map_id, r.session, float(s), len(found) + 1))
                if len(found) == top_k:
                    break
            out.append(QueryNodeMatches(key, tuple(found)))
        return out

    def score_overlap(self, query: Query, scope: Scope, max_results: int = 10) -> list[OverlapScore]:
        """The stored fragments in ``scope`` that share candidate nodes with the query, scored.

        Fragments none of whose nodes is among any query node's ``candidate_k`` nearest stored
        nodes are not listed (their alignment score would be 0).
        """
        if max_results < 1:
            raise ValidationError("max_results", f"must be >= 1, got {max_results}")
        if isinstance(query, str):
            loaded = self._load_at(query, "query.fragment_id")
            candidates = self._candidates(loaded.vectors, scope, loaded.stored.fragment_id, max_results)
            return self._rank(candidates, loaded.fragment, loaded.vectors, max_results, query=loaded)
        vectors = self._encode(query)
        return self._rank(self._candidates(vectors, scope, None, max_results), query, vectors, max_results)

    def align(self, source_id: str, reference_id: str, min_similarity: float | None = None) -> Alignment:
        """Mutual-nearest-neighbour matches, alignment score and registration of two stored fragments."""
        src = self._load_at(source_id, "source_fragment_id")
        ref = self._load_at(reference_id, "reference_fragment_id")
        score, mutual = self._similarity(src.vectors, ref, min_similarity)
        if self._pairs_answer:
            check = self._pair(src, ref)
            overlaps = self._pair_verdict(check, score)
            registration = check.registration
            if registration is None:  # the merge's score gate may have skipped it: the caller asked for the transform
                registration = self._ungated_registration(src, ref)
        else:
            check = self._verify(src.fragment, src.vectors, ref)
            overlaps, registration = check.overlaps, check.registration
        matches = tuple(Correspondence(m.source, m.reference, m.similarity) for m in mutual)
        return Alignment(src.stored, ref.stored, matches, score, score >= self.config.overlap_threshold and overlaps,
                         registration)

    def unified_graph(self, map_id: str, page_size: int = 1000, include_points: bool = False) -> Iterator[GraphPage]:
        """The map's fused graph in pages of ``page_size`` nodes (see :class:`MapMerger`): nodes
        merged across fragments, boxes (and, with ``include_points``, fused points) in the map frame,
        every fragment's pose on the first page. An edge comes in the page where both of its ends
        have appeared."""
        _require(map_id, "map_id")
        if page_size < 1:
            raise ValidationError("page_size", f"must be >= 1, got {page_size}")
        if not self.store.list_fragments(map_id=map_id):
            raise NotFound(f"map {map_id!r} has no fragments")
        return self.merger.graph_pages(map_id, page_size, include_points)

    def _merge_input(self, fragment_id: int) -> tuple[StoredFragment, Fragment, np.ndarray]:
        loaded = self._load(fragment_id)
        return loaded.stored, loaded.fragment, loaded.vectors

    # -- internals ----------------------------------------------------------------------------
    def _encode(self, fragment: Fragment, data: bytes | None = None) -> np.ndarray:
        """float32 (N, D); ``data``: the fragment :func:`packed`, which an encoder in a child
        process (service/encode_process.py) takes instead of packing it again."""
        if data is not None and self._encoder_elsewhere:
            vectors = np.asarray(self.encoder.encode(fragment, data), dtype=np.float32)
        else:
            vectors = np.asarray(self.encoder.encode(fragment), dtype=np.float32)
        assert vectors.shape == (len(fragment.nodes), self.encoder.dim), vectors.shape
        return vectors

    def _query(self, query: Query) -> tuple[list[str], np.ndarray, set[int]]:
        """(query node keys, their vectors float32 (N, D), stored node ids to leave out)."""
        if isinstance(query, str):
            loaded = self._load_at(query, "query.fragment_id")
            return list(loaded.stored.node_keys), loaded.vectors, {int(i) for i in loaded.stored.node_ids}
        return [n.id for n in query.nodes], self._encode(query), set()

    def _resolve(self, scope: Scope) -> tuple[list[str], set[int] | None]:
        """(map ids to search, allowed node ids or None for all of them)."""
        if scope.sessions and not scope.map_id:
            raise ValidationError("scope.sessions", "needs scope.map_id")
        allowed: set[int] | None = None
        if scope.sessions:
            allowed = set()
            for session in scope.sessions:
                for s in self.store.list_fragments(map_id=scope.map_id, session=session):
                    allowed.update(int(i) for i in s.node_ids)
        if scope.fragment_ids:
            chosen: set[int] = set()
            for i, fid in enumerate(scope.fragment_ids):
                s = self._load_at(fid, f"scope.fragment_ids[{i}]").stored
                if not scope.map_id or s.map_id == scope.map_id:
                    chosen.update(int(n) for n in s.node_ids)
            allowed = chosen if allowed is None else allowed & chosen
        map_ids = [scope.map_id] if scope.map_id else [m.map_id for m in self.store.list_maps()]
        return map_ids, allowed

    def _search(self, vectors: np.ndarray, k: int, map_ids: list[str], allowed: set[int] | None):
        """(similarities float32 (Q, k'), node ids int64 (Q, k')), id -1 in empty slots."""
        if (allowed is not None and not allowed) or not map_ids or not len(vectors):
            n = len(vectors)
            return np.zeros((n, 0), dtype=np.float32), np.zeros((n, 0), dtype=np.int64)
        allowed_ids = None if allowed is None else np.fromiter(sorted(allowed), dtype=np.int64, count=len(allowed))
        return self.index.search(np.ascontiguousarray(vectors, dtype=np.float32), k, map_ids=map_ids,
                                 allowed_ids=allowed_ids)

    def _candidates(self, vectors: np.ndarray, scope: Scope, exclude: int | None, limit: int) -> list:
        """The first half of an overlap query: the stored fragments sharing nearest neighbours with
        the query, each as (alignment score, mutual matches, loaded fragment), not yet ordered."""
        map_ids, allowed = self._resolve(scope)
        if not len(vectors):
            return []
        sims, ids = self._search(vectors, self.config.candidate_k, map_ids, allowed)
        refs = self.store.node_refs(sorted({int(i) for i in ids.reshape(-1) if i >= 0}))
        votes: dict[int, list[float]] = {}
        for s, i in zip(sims.reshape(-1), ids.reshape(-1)):
            r = refs.get(int(i))
            if r is not None and r.fragment_id != exclude:
                votes.setdefault(int(r.fragment_id), []).append(float(s))
        ranked = sorted(votes, key=lambda f: (-len(votes[f]), -max(votes[f]), f))
        ranked = ranked[: max(limit, self.config.max_candidates)]
        scored = []
        query = AlignmentQuery(vectors)  # the query's side of every candidate's score, once
        for fid in ranked:
            try:
                ref = self._load(fid)
            except NotFound:  # deleted since the search
                continue
            score, mutual = self._similarity(vectors, ref, None, query)
            scored.append((score, mutual, ref))
        return scored

    def _rank(self, scored: list, fragment: Fragment, vectors: np.ndarray, limit: int, icp: bool = True,
              known: dict[int, PairLink] | None = None, register_below: bool = True,
              query: _Loaded | None = None, posed: dict[int, np.ndarray] | None = None) -> list[OverlapScore]:
        """The second half of an overlap query: order :meth:`_candidates`' list, verify the first
        ``limit``. A stored query (``query``) takes the merge's verification where ``known`` (other
        fragment id -> ``Merged.checked``'s link), else :meth:`_pair` (registered with ICP, or only
        when kept already without ``icp``), else, where ``posed`` (other fragment id -> the map's
        ``T_other_from_query``, ``Merged.posed``) has the pair, a check of that transform
        (:func:`verify_posed`); an inline one is verified here. Without ``register_below``,
        candidates scoring below the overlap threshold are not registered (their verdict is no
        overlap whatever the geometry says; listed without a transform)."""
        known, posed = known or {}, posed or {}
        scored = list(scored)
        # equal scores (a share of nodes: ties are common): those already verified first, then
        # those the map has posed
        scored.sort(key=lambda x: (-x[0], x[2].stored.fragment_id not in known, x[2].stored.fragment_id not in posed,
                                   -len(x[1]), x[2].stored.fragment_id))
        out = []
        for score, mutual, ref in scored[:limit]:  # registration (the costly part) only for those returned
            fid = ref.stored.fragment_id
            above = score >= self.config.overlap_threshold
            check = None
            if query is not None and self._pairs_answer:  # a stored pair: the merge's verification, or the pair's
                if fid in known and self._merge_pairs_reusable:
                    check = oriented(known[fid], str(query.stored.fragment_id), candidates=False)
                    self._count_pair("merge")
                else:
                    check = self._pair(query, ref, register=icp and (above or register_below))
                if check is None and fid in posed and (above or register_below):
                    check = verify_posed(query.fragment, ref.fragment, cosine_similarity(query.vectors, ref.vectors),
                                         posed[fid], self.config.verify,  # its score: the verdict's, below
                                         **self._verdict_embeddings(query.vectors, ref.vectors))
                    self._count_pair("posed")
            if check is not None:  # judged by this question's thresholds
                overlaps = self._pair_verdict(check, score)
            elif above or register_below:
                check = self._verify(fragment, vectors, ref, icp)
                overlaps = check.overlaps
            else:
                out.append(OverlapScore(ref.stored, score, len(mutual), False, None))
                continue
            out.append(OverlapScore(ref.stored, score, len(mutual), above and overlaps, check.registration))
        return out

    @staticmethod
    def _similarity(vectors: np.ndarray, ref: _Loaded, min_similarity: float | None,
                    query: AlignmentQuery | None = None) -> tuple[float, list]:
        """(alignment score, mutual nearest-neighbour matches) of query vectors against a stored
        fragment; ``query``: an :class:`AlignmentQuery` of ``vectors`` made already."""
        score, sim = (query or AlignmentQuery(vectors)).score(ref.vectors)
        mutual = mutual_nearest_neighbours(sim, -np.inf if min_similarity is None else min_similarity)
        return score, mutual

    def _verify(self, fragment: Fragment, vectors: np.ndarray, ref: _Loaded, icp: bool = True) -> Verification:
        """Geometric verification of a fragment against a stored one (box-aware RANSAC over top-k
        candidates, ICP when ``icp`` and both sides have points): the overlap verdict needs it, so
        two rooms that look alike but cannot be put into one frame are not said to overlap."""
        cfg = self.config.verify
        if not icp:
            cfg = dataclasses.replace(cfg, registration=dataclasses.replace(cfg.registration, icp=False))
        return verify_pair(fragment, ref.fragment, cosine_similarity(vectors, ref.vectors), cfg,
                           **self._verdict_embeddings(vectors, ref.vectors))

    def _verdict_embeddings(self, query: np.ndarray, ref: np.ndarray) -> dict:
        """A learned overlap verdict reads both sides' alignment scores: the embeddings for
        verify_pair / verify_posed (the evidence rules judge the geometry alone)."""
        return {} if self.config.verify.verdict is None else {"src_embeddings": query, "ref_embeddings": ref}

    def _load_at(self, fragment_id: str, field_path: str) -> _Loaded:
        """:meth:`_load` of a wire id, errors naming the request field."""
        fid = parse_fragment_id(fragment_id, field_path)
        try:
            return self._load(fid)
        except NotFound:
            raise NotFound(f"{field_path}: no fragment {fid}") from None

    def _load(self, fragment_id: int) -> _Loaded:
        """A stored fragment with its embeddings of the current model version (cached)."""
        hit = self._cache.get(fragment_id)
        if hit is not None:
            return hit
        stored, fragment, vectors = self.store.fragment_with_embeddings(fragment_id, self.model_version)
        loaded = _Loaded(stored, fragment, vectors, _centroids(fragment), tuple(n.points for n in fragment.nodes))
        self._remember(loaded)
        return loaded

    def _remember(self, loaded: _Loaded) -> None:
        self._cache.put(loaded.stored.fragment_id, loaded)

    def _forget(self, fragment_ids: Sequence[int]) -> None:
        for fid in fragment_ids:
            self._cache.pop(int(fid))


def _registration_knobs(config: VerifyConfig) -> tuple:
    """What a verification's registration, verified matches and evidence depend on: two configs
    equal here give the same ones (the verdicts may differ)."""
    return (config.top_k, config.min_candidate_similarity, config.min_similarity, config.temperature,
            config.min_alignment_score, config.registration)


def _upload_compute(given: int | None) -> int:
    if given is None:
        text = os.environ.get("SGALIGN_UPLOAD_COMPUTE", "").strip()
        if not text:
            return max(1, os.cpu_count() or 1)
        try:
            given = int(text)
        except ValueError:
            raise ValueError(f"SGALIGN_UPLOAD_COMPUTE: an integer >= 1, got {text!r}") from None
    if given < 1:
        raise ValueError(f"upload_compute (SGALIGN_UPLOAD_COMPUTE): must be >= 1, got {given}")
    return given


def parse_fragment_id(value: str | int, field_path: str) -> int:
    """A fragment id from the wire (a decimal string) as the store's int."""
    text = str(value).strip()
    if not text:
        raise ValidationError(field_path, "must not be empty")
    if not (text.isascii() and text.isdigit()) or len(text) > 18:
        raise NotFound(f"{field_path}: no fragment {str(value)[:40]!r}")
    return int(text)


def _require(value: str, name: str) -> None:
    if not value or not value.strip():
        raise ValidationError(name, "must not be empty")
