"""The index follower: a background thread that keeps a process's vector index caught up with
the store, so writes made through another server process (a replica on the same PostgreSQL)
become searchable here within about one poll interval.

Each poll reads ``store.last_seq()`` (one indexed ``max(seq)``; a safe watermark, see
store/repository.py) and calls ``index.sync(store)`` only when the store is ahead. Errors are
logged and retried at the next poll (a database restart must not kill the thread).
"""

from __future__ import annotations

import logging
import threading
import time
from contextlib import contextmanager
from typing import TYPE_CHECKING, Iterator

if TYPE_CHECKING:
    from sgalign_server.index.interface import VectorIndex
    from sgalign_server.store.repository import Store

log = logging.getLogger(__name__)


class MergeStateWatcher:
    """Reads the store's change log (kinds, maps, fragment ids only) after its cursor and hands
    it to ``merger.forget_stale`` (map_merge.py), so per-map merge state built in this process
    never misses a fragment another process added or deleted. :meth:`poll` is also called by
    the upload path under the map's lock (store/locks.py) right before merging."""

    def __init__(self, store: "Store", merger, start_seq: int | None = None):  # noqa: ANN001 - a MapMerger
        self.store, self.merger = store, merger
        self.cursor = store.last_seq() if start_seq is None else int(start_seq)
        self._lock = threading.Lock()
        self.pending: set[int] = set()  # this process's committed fragments not merged yet

    @contextmanager
    def merging(self, fragment_id: int) -> Iterator[None]:
        """Mark one of this process's committed fragments as about to be merged here."""
        with self._lock:
            self.pending.add(int(fragment_id))
        try:
            yield
        finally:
            with self._lock:
                self.pending.discard(int(fragment_id))

    def poll(self) -> list[str]:
        """Apply the changes after the cursor; returns the maps whose merge state was dropped."""
        from sqlalchemy import select
        from sqlalchemy.orm import Session

        from sgalign_server.store.models import ChangeRow

        with self._lock:
            with Session(self.store.engine) as s:
                rows = s.execute(select(ChangeRow.seq, ChangeRow.kind, ChangeRow.map_name, ChangeRow.fragment_id)
                                 .where(ChangeRow.seq > self.cursor).order_by(ChangeRow.seq)).all()
            if not rows:
                return []
            self.cursor = int(rows[-1][0])
            dropped = self.merger.forget_stale([(k, m, int(f)) for _, k, m, f in rows
                                                if not (k == "add" and int(f) in self.pending)])
        if dropped:
            log.info("merge state of map(s) %s changed by another process: rebuilt on next use", dropped)
        return dropped


class IndexFollower:
    """Args:
        index: the process's vector index (anything with ``applied_seq`` and ``sync``).
        store: the source of truth.
        interval_s: seconds between polls (> 0).
        watcher: keeps the per-map merge state fresh too (None: index only).
    """

    def __init__(self, index: "VectorIndex", store: "Store", interval_s: float = 0.15,
                 watcher: MergeStateWatcher | None = None):
        if interval_s <= 0:
            raise ValueError(f"follow_interval_s: must be positive, got {interval_s}")
        self.index, self.store, self.interval_s = index, store, float(interval_s)
        self.watcher = watcher
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.polls = 0
        self.catch_ups = 0

    def start(self) -> None:
        if self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name="index-follower", daemon=True)
        self._thread.start()
        log.info("index follower started (poll every %.0f ms)", self.interval_s * 1000)

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def poll_once(self) -> int:
        """One poll: sync when the store is ahead; returns how many changes were applied."""
        self.polls += 1
        last = self.store.last_seq()
        if self.watcher is not None and last > self.watcher.cursor:
            self.watcher.poll()
        if last <= self.index.applied_seq:
            return 0
        applied = self.index.sync(self.store)
        if applied:
            self.catch_ups += 1
            log.debug("index follower applied %d change(s), seq %d", applied, self.index.applied_seq)
        return applied

    def _run(self) -> None:
        failing_since: float | None = None
        while not self._stop.wait(self.interval_s):
            try:
                self.poll_once()
                failing_since = None
            except Exception as exc:  # noqa: BLE001 - keep following; the next poll retries
                if failing_since is None:
                    failing_since = time.monotonic()
                    log.warning("index follower: sync failed, retrying: %s: %s", exc.__class__.__name__, exc)
