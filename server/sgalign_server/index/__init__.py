"""The vector index: a rebuildable cache of the store's embeddings (FAISS in process by default)."""

from sgalign_server.index.faiss_index import FaissIndex
from sgalign_server.index.interface import VectorIndex
from sgalign_server.index.snapshot import SnapshotError

__all__ = ["FaissIndex", "SnapshotError", "VectorIndex"]
