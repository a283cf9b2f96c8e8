"""Per-map locks that hold across processes: the critical section of a map's upload/merge.

``map_lock(store, map_id)`` is a process-local lock on SQLite (one process owns an embedded
store) and, on PostgreSQL, the same process-local lock plus a session-level
``pg_advisory_lock`` on a dedicated connection, so two server replicas on one database never
mutate one map's merge state at the same time. The advisory key is a stable 63-bit hash of the
map id (blake2b), in its own key space next to the store's sequence and migration locks.
"""

from __future__ import annotations

import hashlib
import threading
from contextlib import contextmanager
from typing import TYPE_CHECKING, Iterator

from sqlalchemy import text

if TYPE_CHECKING:
    from sgalign_server.store.repository import Store

_LOCAL: dict[tuple[int, str], threading.Lock] = {}
_LOCAL_GUARD = threading.Lock()


def map_lock_key(map_id: str) -> int:
    """The signed 64-bit pg_advisory_lock key of a map (stable across processes and versions)."""
    digest = hashlib.blake2b(f"sgalign.map:{map_id}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big", signed=True)


def _local_lock(store: "Store", map_id: str) -> threading.Lock:
    with _LOCAL_GUARD:
        return _LOCAL.setdefault((id(store.engine), map_id), threading.Lock())


@contextmanager
def map_lock(store: "Store", map_id: str, *, timeout_s: float | None = None) -> Iterator[None]:
    """Hold ``map_id``'s lock for the block (threads of this process and, on PostgreSQL, every
    process on the same database). Raises TimeoutError when ``timeout_s`` passes first."""
    local = _local_lock(store, map_id)
    if not local.acquire(timeout=-1 if timeout_s is None else timeout_s):
        raise TimeoutError(f"map_id: lock of map {map_id!r} not acquired in {timeout_s} s")
    try:
        if store.dialect != "postgresql":
            yield
            return
        key = map_lock_key(map_id)
        with store.engine.connect() as conn:
            if timeout_s is not None:  # for this transaction only: the connection goes back to the pool after
                conn.execute(text("SELECT set_config('lock_timeout', :ms, true)"), {"ms": f"{int(timeout_s * 1000)}ms"})
            try:
                conn.execute(text("SELECT pg_advisory_lock(:k)"), {"k": key})
            except Exception as exc:  # noqa: BLE001 - lock_timeout surfaces as a DB error
                raise TimeoutError(f"map_id: lock of map {map_id!r} not acquired: {exc}") from exc
            conn.commit()
            try:
                yield
            finally:
                conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": key})
                conn.commit()
    finally:
        local.release()
