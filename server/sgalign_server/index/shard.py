"""One map's vectors in FAISS: exact while small, IVF above a size threshold.

Exact: ``IndexIDMap2(IndexFlatIP)``. IVF: ``IVF{nlist},Flat`` with inner-product metric, trained
on the map's own stored vectors, with a hash-table direct map so removing a few ids costs O(ids),
not a scan of the whole index. IVF rather than HNSW: HNSW cannot remove ids (a delete would mean
a rebuild or tombstones that slowly rot recall), while IVF removes in place and trains in seconds.

An IVF shard searches in three steps. Which lists: the float IVF's coarse quantizer scans every
centroid (at 1M vectors 30 x 4,000 x 512 multiply-adds, ~9 ms of a 30-query call on one thread), so
the probes of an unrestricted search are taken from an HNSW graph over the same centroids instead
(``IndexHNSWFlat``, ~1 ms, 99.9 % the same lists; docs/BENCHMARKS.md "Index"). The graph only picks
probes: every vector's list is still its exact nearest centroid (adds assign with the flat
quantizer), and the graph is rebuilt from the centroids whenever the shard is trained or loaded
(a fraction of a second). Scanning the probed lists of float32 vectors is bound by
memory traffic (2 KiB per vector at D = 512), so the lists are mirrored as 8-bit scalar-quantised
codes (``IndexIVFScalarQuantizer``, 512 B per vector, the same coarse quantizer and the same list
of every vector): the scan runs over the codes for ``RERANK_FACTOR`` x k candidates per query, and
those are re-ranked by their exact float32 inner products, read from the float lists through the
direct map. The similarities returned are therefore exact; only which candidates are considered
is approximate. The codes are derived from the float lists (never stored in snapshots): a
shard read from a snapshot rebuilds them from its lists without touching the coarse quantizer.

Not thread-safe on its own: :class:`~sgalign_server.index.faiss_index.FaissIndex` locks around it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import faiss
import numpy as np

#: Training points per centroid (FAISS warns below 39; more costs training time for no recall).
TRAIN_POINTS_PER_LIST = 48
#: k-means iterations when training (FAISS's default 25 buys little on real embeddings).
TRAIN_ITERATIONS = 12
#: Bytes per read/write call when streaming an index to or from a snapshot.
STREAM_CHUNK = 4 << 20
#: Retrain an IVF shard once it holds this many times the vectors it was trained on.
RETRAIN_GROWTH = 4.0
#: Candidates scanned on the 8-bit codes per result, re-ranked by exact inner product.
RERANK_FACTOR = 4
#: ... and at least this many more than k (small k: near-ties among the codes).
RERANK_EXTRA = 30
#: HNSW graph over the centroids (probe selection): links per node, construction breadth, and
#: search breadth (at least this, and at least 2 x nprobe).
HNSW_LINKS = 32
HNSW_EF_CONSTRUCTION = 80
HNSW_EF_SEARCH = 48
#: The 8-bit codes' range per dimension: the stored vectors' min..max widened by this share of it
#: on either side (later vectors beyond it are clipped, which only blurs their candidate score).
SQ_MARGIN = 0.05


def default_nlist(n: int) -> int:
    """~4 sqrt(n) lists, but never fewer than ~39 training points per list."""
    return max(1, min(int(4 * math.sqrt(n)), n // 39))


def _codes_index(ivf: faiss.IndexIVF, lo: np.ndarray, hi: np.ndarray) -> faiss.IndexIVFScalarQuantizer:
    """An empty 8-bit scalar-quantised IVF sharing ``ivf``'s coarse quantizer, its per-dimension
    range ``lo``..``hi`` (float32 (d,)) widened by SQ_MARGIN."""
    span = np.maximum(hi - lo, 1e-6)
    bounds = np.stack([lo - SQ_MARGIN * span, hi + SQ_MARGIN * span]).astype(np.float32)
    codes = faiss.IndexIVFScalarQuantizer(ivf.quantizer, ivf.d, ivf.nlist, faiss.ScalarQuantizer.QT_8bit,
                                          faiss.METRIC_INNER_PRODUCT, False)
    codes.sq.train(bounds)  # min/max range statistic over two rows = exactly these bounds
    codes.is_trained = True
    # Split the queries over the threads inside search_preassigned too (the default mode splits
    # them only in search(), so a preassigned search would run on one thread).
    codes.parallel_mode = 3
    return codes


def _float_lists(ivf: faiss.IndexIVF):  # noqa: ANN202 - yields (list_no, ids view, vectors view)
    """Every non-empty inverted list of a float IVF as zero-copy views (valid until it changes)."""
    lists = ivf.invlists
    for lst in range(ivf.nlist):
        size = lists.list_size(lst)
        if size:
            ids = faiss.rev_swig_ptr(lists.get_ids(lst), size)
            vecs = faiss.rev_swig_ptr(lists.get_codes(lst), size * lists.code_size).view(np.float32)
            yield lst, ids, vecs.reshape(size, ivf.d)


@dataclass
class Shard:
    dim: int
    index: faiss.Index = None  # type: ignore[assignment]
    trained_on: int = 0  # vectors the IVF was trained on (0: exact)
    max_id: int = -1  # the largest id ever added (new ids above it cannot be present)
    _keep: list = field(default_factory=list, repr=False)
    #: IVF only: the 8-bit codes' range (float32 (2, dim): the per-dimension min and max of the
    #: vectors it was trained on); kept in snapshots so a loaded shard encodes exactly as before.
    codes_range: np.ndarray | None = None
    _codes: faiss.IndexIVFScalarQuantizer | None = field(default=None, repr=False)  # IVF only
    _probes: faiss.IndexHNSWFlat | None = field(default=None, repr=False)  # IVF only: over the centroids

    def __post_init__(self) -> None:
        if self.index is None:
            self.index = faiss.IndexIDMap2(faiss.IndexFlatIP(self.dim))
        if self.trained_on and self._codes is None:
            self._mirror_codes()

    def _mirror_codes(self) -> None:
        """(Re)build the 8-bit codes of every vector from the float lists, list by list (their
        range: ``codes_range``, else the min and max of the vectors now stored)."""
        ivf = faiss.extract_index_ivf(self.index)
        if self.codes_range is None:
            lo = np.full(self.dim, np.inf, np.float32)
            hi = np.full(self.dim, -np.inf, np.float32)
            for _, _, vecs in _float_lists(ivf):
                np.minimum(lo, vecs.min(axis=0), out=lo)
                np.maximum(hi, vecs.max(axis=0), out=hi)
            if not np.isfinite(lo).all():  # no vectors at all
                lo, hi = np.full(self.dim, -1.0, np.float32), np.full(self.dim, 1.0, np.float32)
            self.codes_range = np.stack([lo, hi])
        lo, hi = np.asarray(self.codes_range, np.float32)
        codes = _codes_index(ivf, lo, hi)
        for lst, ids, vecs in _float_lists(ivf):
            packed = codes.sq.compute_codes(np.ascontiguousarray(vecs))
            codes.invlists.add_entries(lst, len(ids), faiss.swig_ptr(ids), faiss.swig_ptr(packed))
        codes.ntotal = ivf.ntotal
        self._codes = codes
        probes = faiss.IndexHNSWFlat(self.dim, HNSW_LINKS, faiss.METRIC_INNER_PRODUCT)
        probes.hnsw.efConstruction = HNSW_EF_CONSTRUCTION
        probes.add(ivf.quantizer.reconstruct_n(0, ivf.nlist))
        self._probes = probes

    @property
    def kind(self) -> str:
        return "ivf" if self.trained_on else "exact"

    @property
    def ntotal(self) -> int:
        return int(self.index.ntotal)

    @property
    def nlist(self) -> int:
        return int(faiss.extract_index_ivf(self.index).nlist) if self.trained_on else 0

    # -- contents ----------------------------------------------------------------------------
    def contents(self) -> tuple[np.ndarray, np.ndarray]:
        """(ids int64 (n,), vectors float32 (n, dim)) of everything stored, in no set order."""
        n, d = self.ntotal, self.dim
        if not self.trained_on:
            ids = faiss.vector_to_array(self.index.id_map).astype(np.int64)
            flat = faiss.downcast_index(self.index.index)
            vecs = faiss.vector_to_array(flat.codes).view(np.float32).reshape(n, d).copy()
            return ids, vecs
        ids_parts, vec_parts = [], []
        for _, ids, vecs in _float_lists(faiss.extract_index_ivf(self.index)):
            ids_parts.append(ids)  # views: concatenate copies them before anything changes
            vec_parts.append(vecs)
        if not ids_parts:
            return np.zeros(0, np.int64), np.zeros((0, d), np.float32)
        return np.concatenate(ids_parts).astype(np.int64), np.concatenate(vec_parts)

    # -- writes ------------------------------------------------------------------------------
    def remove(self, ids: np.ndarray) -> None:
        if not len(ids) or not self.ntotal:
            return
        ids = np.ascontiguousarray(ids, dtype=np.int64)
        if self.trained_on:  # the hash-table direct map accepts only an array selector
            self.index.remove_ids(faiss.IDSelectorArray(len(ids), faiss.swig_ptr(ids)))
            # the codes have no direct map: one pass over their ids (~1M hash look-ups, a few ms)
            self._codes.remove_ids(faiss.IDSelectorBatch(len(ids), faiss.swig_ptr(ids)))
        else:
            self.index.remove_ids(faiss.IDSelectorBatch(len(ids), faiss.swig_ptr(ids)))

    def needs_retrain(self, exact_max: int) -> bool:
        """Exact above ``exact_max``, or IVF grown past RETRAIN_GROWTH x what it was trained on."""
        n = self.ntotal
        return (not self.trained_on and n > exact_max) or bool(self.trained_on and n > RETRAIN_GROWTH * self.trained_on)

    def add(self, ids: np.ndarray, vectors: np.ndarray, *, exact_max: int, nlist: int | None,
            retrain: bool = True) -> None:
        """Upsert; ``vectors`` already float32 L2-normalised. With ``retrain``, switches exact ->
        IVF or retrains here when :meth:`needs_retrain` (else the caller does it elsewhere)."""
        if not len(ids):
            return
        ids, vectors = _last_of_each(ids, vectors)
        if int(ids.min()) <= self.max_id:
            self.remove(ids)  # some may be present already: replace, never duplicate
        self.index.add_with_ids(vectors, ids)
        if self.trained_on:
            self._codes.add_with_ids(vectors, ids)  # same quantizer: the same list as the floats
        self.max_id = max(self.max_id, int(ids.max()))
        if retrain and self.needs_retrain(exact_max):
            all_ids, all_vecs = self.contents()
            self.build(all_ids, all_vecs, exact_max=exact_max, nlist=nlist)

    def build(self, ids: np.ndarray, vectors: np.ndarray, *, exact_max: int, nlist: int | None) -> None:
        """Replace the content with exactly these vectors (choosing exact or IVF by their count)."""
        n = len(ids)
        if n <= exact_max:
            index = faiss.IndexIDMap2(faiss.IndexFlatIP(self.dim))
            if n:
                index.add_with_ids(vectors, ids)
            self.index, self.trained_on, self._codes, self._probes, self.codes_range = index, 0, None, None, None
        else:
            lists = nlist or default_nlist(n)
            index = faiss.index_factory(self.dim, f"IVF{lists},Flat", faiss.METRIC_INNER_PRODUCT)
            ivf = faiss.extract_index_ivf(index)
            ivf.cp.niter = TRAIN_ITERATIONS
            ivf.cp.max_points_per_centroid = TRAIN_POINTS_PER_LIST
            ivf.cp.seed = 1234
            index.train(vectors)
            ivf.set_direct_map_type(faiss.DirectMap.Hashtable)
            index.add_with_ids(vectors, ids)
            self.index, self.trained_on, self.codes_range = index, n, None
            self._mirror_codes()
        self.max_id = int(ids.max()) if n else -1

    # -- reads -------------------------------------------------------------------------------
    def search(self, queries: np.ndarray, k: int, nprobe: int,
               allowed: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """FAISS search (releases the GIL): (sims float32 (Q, k), ids int64 (Q, k))."""
        sel = None
        if allowed is not None:
            sel = faiss.IDSelectorBatch(len(allowed), faiss.swig_ptr(allowed))
        if self.trained_on:
            probe = nprobe
            if allowed is not None:
                # Only a share of each probed list is allowed: probe proportionally more lists so
                # as many allowed candidates are scored as an unrestricted search scores (a small
                # allowed set thus scans every list: exact over the allowed ids).
                share = min(1.0, len(allowed) / max(1, self.ntotal))
                probe = math.ceil(nprobe / share)
            probe = min(probe, self.nlist)
            wide = min(self.ntotal, max(RERANK_FACTOR * k, k + RERANK_EXTRA))
            if sel is not None:  # many lists (proportionally more probes): the flat quantizer
                _, candidates = self._codes.search(queries, wide, params=faiss.SearchParametersIVF(nprobe=probe, sel=sel))
            else:
                candidates = self._scan(queries, wide, probe)
            return self._rerank(queries, candidates, k)
        params = faiss.SearchParameters(sel=sel) if sel is not None else None
        sims, ids = self.index.search(queries, k, params=params)
        return sims, ids

    def _scan(self, queries: np.ndarray, wide: int, nprobe: int) -> np.ndarray:
        """Candidate ids int64 (Q, wide) from the codes of the ``nprobe`` lists the HNSW graph
        picks per query (parameters per call: concurrent searches share the indexes)."""
        hnsw = faiss.SearchParametersHNSW()
        hnsw.efSearch = max(HNSW_EF_SEARCH, 2 * nprobe)
        queries = np.ascontiguousarray(queries, dtype=np.float32)
        dist, lists = self._probes.search(queries, nprobe, params=hnsw)
        n = len(queries)
        out_d = np.empty((n, wide), dtype=np.float32)
        out_i = np.empty((n, wide), dtype=np.int64)
        params = faiss.SearchParametersIVF(nprobe=nprobe)
        # the C++ call: the Python wrapper takes no parameters, and the index's own nprobe is
        # state shared by concurrent searches
        self._codes.search_preassigned_c(n, faiss.swig_ptr(queries), wide, faiss.swig_ptr(lists), faiss.swig_ptr(dist),
                                         faiss.swig_ptr(out_d), faiss.swig_ptr(out_i), False, params)
        return out_i

    def _rerank(self, queries: np.ndarray, candidates: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The top ``k`` of ``candidates`` int64 (Q, m) (-1 = none) by exact inner product."""
        rows, cols = np.nonzero(candidates >= 0)
        sims = np.full(candidates.shape, -np.inf, dtype=np.float32)
        if len(rows):
            vecs = self.index.reconstruct_batch(candidates[rows, cols])  # via the hash-table direct map
            sims[rows, cols] = np.einsum("ij,ij->i", vecs, queries[rows])
        order = np.argsort(-sims, axis=1, kind="stable")[:, :k]
        top_sims = np.take_along_axis(sims, order, axis=1)
        top_ids = np.take_along_axis(candidates, order, axis=1)
        top_ids[np.isneginf(top_sims)] = -1
        return top_sims, top_ids

    @staticmethod
    def read_from(dim: int, read, trained_on: int, max_id: int,  # noqa: ANN001 - read(n) -> bytes
                  codes_range: np.ndarray | None = None) -> "Shard":
        """A shard from a stream written by :meth:`write_to` (FAISS's own index format); an IVF
        shard's 8-bit codes are rebuilt from its lists (in ``codes_range`` when given)."""
        index = faiss.read_index(faiss.PyCallbackIOReader(read, STREAM_CHUNK))
        if index.d != dim:
            raise ValueError(f"shard has dimension {index.d}, expected {dim}")
        if codes_range is not None:
            codes_range = np.asarray(codes_range, dtype=np.float32)
            if codes_range.shape != (2, dim) or not np.isfinite(codes_range).all():
                raise ValueError(f"codes range of shape {codes_range.shape}, expected (2, {dim})")
        return Shard(dim=dim, index=index, trained_on=trained_on, max_id=max_id, codes_range=codes_range)

    def write_to(self, write) -> None:  # noqa: ANN001 - write(bytes)
        """Stream the index out in FAISS's format (no in-memory copy of it)."""
        faiss.write_index(self.index, faiss.PyCallbackIOWriter(write, STREAM_CHUNK))


def _last_of_each(ids: np.ndarray, vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One row per id, the last given (a replay batch may hold a fragment's add and its
    re-embedding: the later vectors win, as two separate adds would have it)."""
    if len(np.unique(ids)) == len(ids):
        return ids, vectors
    _, last_from_end = np.unique(ids[::-1], return_index=True)
    keep = np.sort(len(ids) - 1 - last_from_end)
    return ids[keep], vectors[keep]
