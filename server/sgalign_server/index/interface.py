"""The one small interface every vector index backend implements (FAISS in process today; a
Milvus backend later), so the use cases in ``maps.py`` never see which one runs.

Contract: vectors are float32 L2-normalised, similarity is the inner product (= cosine); ids are
the store's global node ids (int64); every search is scoped to maps (the tenancy unit) and
optionally to allowed ids; the index is a cache of the store that knows the last sequence number
it applied and catches up with :meth:`sync`. Replaying a change twice is harmless (adds upsert,
removes of absent ids are no-ops).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, Sequence, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from sgalign_server.store.repository import Store


@runtime_checkable
class VectorIndex(Protocol):
    dim: int
    model_version: str
    applied_seq: int  # the last store sequence number reflected in the index

    def add(self, map_id: str, node_ids: np.ndarray, vectors: np.ndarray) -> None:
        """Insert or replace: ``node_ids`` int64 (n,), ``vectors`` float32 (n, dim)."""
        ...

    def remove(self, map_id: str, node_ids: np.ndarray) -> None:
        """Remove ids of a map; absent ids are ignored."""
        ...

    def search(self, queries: np.ndarray, k: int, *, map_ids: Sequence[str],
               allowed_ids: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Top ``k`` per query over ``map_ids`` (restricted to ``allowed_ids`` int64 when given).

        Returns (similarities float32 (Q, k), node ids int64 (Q, k)), best first; missing slots
        have id -1 and similarity -inf.
        """
        ...

    def count(self, map_id: str) -> int: ...

    def __len__(self) -> int: ...

    def sync(self, store: "Store") -> int:
        """Apply the store's changes after ``applied_seq``; returns how many were applied."""
        ...

    def sync_own(self, store: "Store", seq: int, map_id: str, node_ids: np.ndarray, vectors: np.ndarray,
                 model_version: str) -> int:
        """:meth:`sync` right after the caller's own add (change ``seq``, with its vectors), which
        an index may apply from those vectors; on return every change up to ``seq`` is applied."""
        ...

    def rebuild(self, store: "Store") -> None:
        """Replace the whole content with the store's embeddings of ``model_version``."""
        ...
