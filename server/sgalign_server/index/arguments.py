"""Argument checks every vector index backend shares (so FAISS and Milvus refuse the same input
with the same message and pad results the same way)."""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np


def checked_vectors(vectors: np.ndarray, dim: int, what: str) -> np.ndarray:
    """A float32 C-contiguous copy of (n, dim) finite ``vectors``; ``what`` names them in errors."""
    arr = np.asarray(vectors, dtype=np.float32)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValueError(f"{what}: shape {tuple(arr.shape)}, expected (n, {dim})")
    if not np.isfinite(arr).all():
        raise ValueError(f"{what}: contains NaN or Inf")
    return np.array(arr, dtype=np.float32, order="C", copy=True)


def node_ids(ids: np.ndarray, n: int | None = None) -> np.ndarray:
    """int64 (n,) node ids; ``n`` checks there is one id per vector."""
    out = np.ascontiguousarray(np.asarray(ids).reshape(-1), dtype=np.int64)
    if n is not None and len(out) != n:
        raise ValueError(f"node_ids: {len(out)} ids for {n} vectors")
    return out


def search_arguments(queries: np.ndarray, k: int, map_ids: Sequence[str], allowed_ids: np.ndarray | None, dim: int,
                     normalise: Callable[[np.ndarray, int, str], np.ndarray]):
    """Checked search inputs and the padded outputs.

    Returns (q float32 (Q, dim) unit rows, allowed int64 sorted unique or None, out_sims float32
    (Q, k) filled with -inf, out_ids int64 (Q, k) filled with -1, nothing_to_search).
    """
    if k <= 0:
        raise ValueError(f"k: must be positive, got {k}")
    if isinstance(map_ids, str):
        raise TypeError("map_ids: a sequence of map ids, not one string")
    q = normalise(queries, dim, "queries")
    allowed = None if allowed_ids is None else np.unique(node_ids(allowed_ids))
    out_sims = np.full((len(q), k), -np.inf, dtype=np.float32)
    out_ids = np.full((len(q), k), -1, dtype=np.int64)
    empty = not len(q) or (allowed is not None and not len(allowed))
    return q, allowed, out_sims, out_ids, empty
