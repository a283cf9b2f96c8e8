"""Group commit: concurrent writers share one transaction (one fsync) without weakening durability.

A caller hands its item to :meth:`GroupCommit.submit` and blocks. One of the waiting callers is
the *leader*: it takes everything queued (up to ``max_batch`` items), runs ``commit`` on the
batch (one database transaction, committed before it returns), hands every caller of the batch
its own result and repeats until its own item is done; then the next waiting caller leads.
Callers that arrive while a commit is running queue up behind it and go into the next one, so
under load a transaction carries many writes and at low load (one caller) it is one write, with
no timer and no added latency.

Durability per caller is unchanged: :meth:`submit` returns only after the transaction that holds
the caller's rows has committed, so an acknowledgement never precedes its commit. A failed batch
commits nothing; it is retried item by item so one bad item fails only its own caller.

``commit(batch)`` returns one entry per item, in order: the item's result, or an exception
instance that :meth:`submit` raises in that item's caller (e.g. a duplicate key).
"""

from __future__ import annotations

import threading
from typing import Callable, Generic, Sequence, TypeVar

T = TypeVar("T")
R = TypeVar("R")

_PENDING = object()


class _Ticket(Generic[T]):
    __slots__ = ("item", "outcome")

    def __init__(self, item: T):
        self.item = item
        self.outcome: object = _PENDING

    @property
    def done(self) -> bool:
        return self.outcome is not _PENDING


class GroupCommit(Generic[T, R]):
    """Batches concurrent :meth:`submit` calls into calls of ``commit``; thread-safe."""

    def __init__(self, commit: Callable[[list[T]], Sequence[R | BaseException]], *, max_batch: int = 64):
        if max_batch < 1:
            raise ValueError(f"max_batch: must be >= 1, got {max_batch}")
        self._commit = commit
        self.max_batch = max_batch
        self._cond = threading.Condition(threading.Lock())
        self._queue: list[_Ticket[T]] = []
        self._leading = False
        #: Statistics: number of commits run and items committed through them.
        self.commits = 0
        self.items = 0

    def submit(self, item: T) -> R:
        """Commit ``item`` (in a batch with whatever else is queued); its result once committed."""
        ticket: _Ticket[T] = _Ticket(item)
        with self._cond:
            self._queue.append(ticket)
            while not ticket.done and self._leading:
                self._cond.wait()
            if not ticket.done:
                self._leading = True
        if not ticket.done:
            self._lead(ticket)
        outcome = ticket.outcome
        if isinstance(outcome, BaseException):
            raise outcome
        return outcome  # type: ignore[return-value]

    def _lead(self, mine: _Ticket[T]) -> None:
        try:
            while not mine.done:
                with self._cond:
                    batch = self._queue[:self.max_batch]
                    del self._queue[:self.max_batch]
                outcomes = self._run(batch)
                with self._cond:
                    for ticket, outcome in zip(batch, outcomes):
                        ticket.outcome = outcome
                    self.commits += 1
                    self.items += len(batch)
                    self._cond.notify_all()
        finally:
            with self._cond:
                self._leading = False
                self._cond.notify_all()  # a waiting caller takes over (or finds its item done)

    def _run(self, batch: list[_Ticket[T]]) -> list[object]:
        items = [t.item for t in batch]
        try:
            outcomes = list(self._commit(items))
            if len(outcomes) != len(items):
                raise RuntimeError(f"group commit: {len(outcomes)} results for {len(items)} items")
            return outcomes
        except BaseException as exc:  # noqa: BLE001 - handed to the callers, never swallowed
            if len(items) == 1:
                return [exc]
        # The batch committed nothing: one transaction per item, so each caller gets its own fate.
        out: list[object] = []
        for item in items:
            try:
                out.extend(self._commit([item]))
            except BaseException as exc:  # noqa: BLE001 - raised in that item's caller
                out.append(exc)
        return out
