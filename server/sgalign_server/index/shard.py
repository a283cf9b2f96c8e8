"""One map's vectors in FAISS: exact while small, IVF above a size threshold.

Exact: ``IndexIDMap2(IndexFlatIP)``. IVF: ``IVF{nlist},Flat`` with inner-product metric, trained
on the map's own stored vectors, with a hash-table direct map so removing a few ids costs O(ids),
not a scan of the whole index. IVF rather than HNSW: HNSW cannot remove ids (a delete would mean
a rebuild or tombstones that slowly rot recall), while IVF removes in place, trains in seconds
and, on clustered embeddings like ours, reaches recall@10 >= 0.95 at nprobe 16.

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


def default_nlist(n: int) -> int:
    """~4 sqrt(n) lists, but never fewer than ~39 training points per list."""
    return max(1, min(int(4 * math.sqrt(n)), n // 39))


@dataclass
class Shard:
    dim: int
    index: faiss.Index = None  # type: ignore[assignment]
    trained_on: int = 0  # vectors the IVF was trained on (0: exact)
    max_id: int = -1  # the largest id ever added (new ids above it cannot be present)
    _keep: list = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        if self.index is None:
            self.index = faiss.IndexIDMap2(faiss.IndexFlatIP(self.dim))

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
        ivf = faiss.extract_index_ivf(self.index)
        lists = ivf.invlists
        ids_parts, vec_parts = [], []
        for lst in range(ivf.nlist):
            size = lists.list_size(lst)
            if not size:
                continue
            ids_parts.append(faiss.rev_swig_ptr(lists.get_ids(lst), size).copy())
            codes = faiss.rev_swig_ptr(lists.get_codes(lst), size * lists.code_size)
            vec_parts.append(np.frombuffer(codes.tobytes(), dtype=np.float32).reshape(size, d))
        if not ids_parts:
            return np.zeros(0, np.int64), np.zeros((0, d), np.float32)
        return np.concatenate(ids_parts).astype(np.int64), np.concatenate(vec_parts)

    # -- writes ------------------------------------------------------------------------------
    def remove(self, ids: np.ndarray) -> None:
        if not len(ids) or not self.ntotal:
            return
        ids = np.ascontiguousarray(ids, dtype=np.int64)
        if self.trained_on:  # the hash-table direct map accepts only an array selector
            sel = faiss.IDSelectorArray(len(ids), faiss.swig_ptr(ids))
        else:
            sel = faiss.IDSelectorBatch(len(ids), faiss.swig_ptr(ids))
        self.index.remove_ids(sel)

    def add(self, ids: np.ndarray, vectors: np.ndarray, *, exact_max: int, nlist: int | None) -> None:
        """Upsert; ``vectors`` already float32 L2-normalised. May switch exact -> IVF or retrain."""
        if not len(ids):
            return
        if int(ids.min()) <= self.max_id:
            self.remove(ids)  # some may be present already: replace, never duplicate
        self.index.add_with_ids(vectors, ids)
        self.max_id = max(self.max_id, int(ids.max()))
        n = self.ntotal
        if (not self.trained_on and n > exact_max) or (self.trained_on and n > RETRAIN_GROWTH * self.trained_on):
            all_ids, all_vecs = self.contents()
            self.build(all_ids, all_vecs, exact_max=exact_max, nlist=nlist)

    def build(self, ids: np.ndarray, vectors: np.ndarray, *, exact_max: int, nlist: int | None) -> None:
        """Replace the content with exactly these vectors (choosing exact or IVF by their count)."""
        n = len(ids)
        if n <= exact_max:
            index = faiss.IndexIDMap2(faiss.IndexFlatIP(self.dim))
            if n:
                index.add_with_ids(vectors, ids)
            self.index, self.trained_on = index, 0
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
            self.index, self.trained_on = index, n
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
            params = faiss.SearchParametersIVF(nprobe=min(probe, self.nlist), sel=sel)
        else:
            params = faiss.SearchParameters(sel=sel) if sel is not None else None
        sims, ids = self.index.search(queries, k, params=params)
        return sims, ids

    @staticmethod
    def read_from(dim: int, read, trained_on: int, max_id: int) -> "Shard":  # noqa: ANN001 - read(n) -> bytes
        """A shard from a stream written by :meth:`write_to` (FAISS's own index format)."""
        index = faiss.read_index(faiss.PyCallbackIOReader(read, STREAM_CHUNK))
        if index.d != dim:
            raise ValueError(f"shard has dimension {index.d}, expected {dim}")
        return Shard(dim=dim, index=index, trained_on=trained_on, max_id=max_id)

    def write_to(self, write) -> None:  # noqa: ANN001 - write(bytes)
        """Stream the index out in FAISS's format (no in-memory copy of it)."""
        faiss.write_index(self.index, faiss.PyCallbackIOWriter(write, STREAM_CHUNK))
