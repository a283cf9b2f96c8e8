"""The store's value types (frozen): what the repository returns."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StoredFragment:
    """A fragment's identity in the store. ``node_ids`` (global ids) and ``node_keys`` (the
    client's node ids) follow the fragment's node order."""

    fragment_id: int
    map_id: str
    session: str
    key: str
    content_hash: str
    node_ids: tuple[int, ...]
    node_keys: tuple[str, ...]
    seq: int
    created_at: float
    model_version: str
    num_edges: int


@dataclass(frozen=True)
class NodeRef:
    node_id: int
    node_key: str
    fragment_id: int
    map_id: str
    session: str


@dataclass(frozen=True)
class Change:
    """One replayable write. ``node_ids`` int64 (n,); ``vectors`` float32 (n, D) for an ``add``,
    None for a ``delete`` (a tombstone: remove these ids)."""

    seq: int
    kind: str  # "add" | "delete"
    map_id: str
    node_ids: np.ndarray
    vectors: np.ndarray | None


@dataclass(frozen=True)
class MapInfo:
    map_id: str
    num_sessions: int
    num_fragments: int
    num_nodes: int


@dataclass(frozen=True)
class SessionInfo:
    map_id: str
    session: str
    num_fragments: int
    num_nodes: int
    first_upload: float  # seconds since the epoch
    last_upload: float
