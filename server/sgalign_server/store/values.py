"""The store's value types (frozen): what the repository returns."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: UTF-8 bytes of a stored map, session or fragment key name: they sit in unique B-tree indexes, whose
#: entries PostgreSQL caps at 2,704 bytes (as many bytes as the default characters of any string).
MAX_NAME_BYTES = 2_000


def check_names(fragment) -> None:  # noqa: ANN001 - a sgalign_client Fragment
    """LimitExceeded naming the field when a fragment's map, session or key name is longer than
    :data:`MAX_NAME_BYTES` in UTF-8."""
    from sgalign_client.fragment import LimitExceeded

    for name in ("map_id", "session", "key"):
        size = len(getattr(fragment, name).encode())
        if size > MAX_NAME_BYTES:
            raise LimitExceeded(name, f"{size} bytes (UTF-8) exceed the limit of {MAX_NAME_BYTES} for a stored name")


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
