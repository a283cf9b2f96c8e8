"""The persistent store: the source of truth for fragments, nodes, edges, embeddings and the
change log (a monotonic sequence number on every write) that the vector index replays."""

from sgalign_server.store.errors import DuplicateKey, NotFound, StoreError
from sgalign_server.store.repository import Change, MapInfo, NodeRef, SessionInfo, Store, StoredFragment

__all__ = [
    "Change", "DuplicateKey", "MapInfo", "NodeRef", "NotFound", "SessionInfo", "Store", "StoreError",
    "StoredFragment",
]
