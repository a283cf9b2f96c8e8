"""GroupCommit's batching and hand-over logic (the store's use of it: tests/integration/test_group_commit.py)."""

from __future__ import annotations

import threading
import time

import pytest

from sgalign_server.store.group_commit import GroupCommit


class Ledger:
    """A commit function that records its batches; the first call can be held back."""

    def __init__(self, hold_first: bool = False):
        self.batches: list[list[int]] = []
        self.release = threading.Event()
        self.entered = threading.Event()
        self._hold = hold_first
        self._lock = threading.Lock()

    def __call__(self, batch: list[int]) -> list[object]:
        self.entered.set()
        if self._hold:
            self._hold = False
            assert self.release.wait(timeout=20)
        if any(x < 0 for x in batch) and len(batch) > 1:
            raise RuntimeError("a negative item spoils its batch")
        with self._lock:
            self.batches.append(list(batch))
        return [ValueError(f"item {x} refused") if x < 0 else x * 10 for x in batch]


def _wait_for(cond, timeout: float = 20.0) -> None:  # noqa: ANN001
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.002)


def _run(group: GroupCommit, items: list[int], results: dict, errors: dict) -> list[threading.Thread]:
    def one(x: int) -> None:
        try:
            results[x] = group.submit(x)
        except Exception as exc:  # noqa: BLE001 - checked by the test
            errors[x] = exc

    threads = [threading.Thread(target=one, args=(x,)) for x in items]
    for t in threads:
        t.start()
    return threads


def _behind_a_held_commit(group: GroupCommit, ledger: Ledger, items: list[int], while_held=None) -> tuple[dict, dict]:  # noqa: ANN001
    """Submit item 0, hold its commit, queue ``items`` behind it, then release; (results, errors)
    once every caller returned. ``while_held(results)`` runs while the first commit is held."""
    results: dict = {}
    errors: dict = {}
    first = _run(group, [0], results, errors)
    assert ledger.entered.wait(timeout=20)
    rest = _run(group, items, results, errors)
    _wait_for(lambda: len(group._queue) == len(items))
    if while_held is not None:
        while_held(results)
    ledger.release.set()
    for t in first + rest:
        t.join(timeout=20)
    return results, errors


def test_a_single_caller_commits_alone():
    ledger = Ledger()
    group = GroupCommit(ledger)
    assert [group.submit(i) for i in range(3)] == [0, 10, 20]
    assert ledger.batches == [[0], [1], [2]] and group.commits == 3 and group.items == 3


def test_callers_queued_during_a_commit_share_the_next_one():
    ledger = Ledger(hold_first=True)
    group = GroupCommit(ledger)

    def nobody_answered_yet(results: dict) -> None:
        assert results == {}  # nobody is answered before the commit holding their item returns

    results, errors = _behind_a_held_commit(group, ledger, list(range(1, 11)), nobody_answered_yet)
    assert not errors and results == {i: i * 10 for i in range(11)}
    assert ledger.batches[0] == [0] and sorted(ledger.batches[1]) == list(range(1, 11)) and len(ledger.batches) == 2


def test_max_batch_splits_and_every_item_is_committed_once():
    ledger = Ledger(hold_first=True)
    group = GroupCommit(ledger, max_batch=4)
    results, errors = _behind_a_held_commit(group, ledger, list(range(1, 11)))
    assert results == {i: i * 10 for i in range(11)} and not errors
    assert all(len(b) <= 4 for b in ledger.batches)
    assert sorted(x for b in ledger.batches for x in b) == list(range(11))


def test_a_failed_batch_is_retried_item_by_item():
    ledger = Ledger(hold_first=True)
    group = GroupCommit(ledger)
    results, errors = _behind_a_held_commit(group, ledger, [1, -2, 3])
    assert results == {0: 0, 1: 10, 3: 30}
    assert list(errors) == [-2] and isinstance(errors[-2], ValueError)
    assert [b for b in ledger.batches if len(b) > 1] == []  # the spoilt batch committed nothing


def test_an_exception_reaches_only_its_caller_and_leadership_moves_on():
    def commit(batch: list[int]) -> list[object]:
        if batch == [7]:
            raise OSError("disk on fire")
        return [x for x in batch]

    group = GroupCommit(commit)
    with pytest.raises(OSError, match="disk on fire"):
        group.submit(7)
    assert group.submit(8) == 8  # the failed leader handed over


def test_max_batch_must_be_positive():
    with pytest.raises(ValueError, match="max_batch"):
        GroupCommit(lambda b: b, max_batch=0)
