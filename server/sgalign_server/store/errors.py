"""Errors of the store. The service maps them to status codes at its edge."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sgalign_server.store.repository import StoredFragment


class StoreError(RuntimeError):
    """Any failure of the persistent store that is not a bug (bad URL, missing database, ...)."""


class NotFound(StoreError, LookupError):
    """A fragment, session or embedding that is not in the store (maps to NOT_FOUND)."""


class DuplicateKey(StoreError):
    """A fragment whose non-empty ``(map_id, key)`` is already stored (maps to ALREADY_EXISTS
    unless ``existing.content_hash`` equals the new content's hash: then it is an idempotent retry).

    Attributes:
        existing: the fragment stored earlier under that key.
    """

    def __init__(self, existing: "StoredFragment"):
        self.existing = existing
        super().__init__(
            f"key: fragment key {existing.key!r} already exists in map {existing.map_id!r} "
            f"(fragment {existing.fragment_id})"
        )
