"""Crash durability: 8 clients upload keyed fragments to `sgalign-server serve` (a separate
process), which is SIGKILLed mid-ingest and restarted on the same data, twice (the second time
with its index snapshot deleted). Every acknowledged fragment is there with its embeddings,
nothing is half-written, the index holds exactly the store's rows and MatchNodes answers as a
clean rebuild does. SQLite and PostgreSQL. benchmarks/crash_cycles.py runs 20 cycles."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from sgalign_server.store.testing import postgres_unreachable_reason, temporary_postgres_database

_BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "crash_cycles.py"


def _crash_cycles():  # noqa: ANN202 - the benchmark module, which holds the harness
    spec = importlib.util.spec_from_file_location("crash_cycles", _BENCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("crash_cycles", module)  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _check(reports) -> None:  # noqa: ANN001
    assert len(reports) == 2
    for r in reports:
        assert r.acked_in_cycle > 0, r
        assert (r.lost, r.half_written, r.index_mismatch, r.match_mismatch, r.graph_mismatch) == (0, 0, 0, 0, 0), r
    assert [r.snapshot_lost for r in reports] == [False, True]


@pytest.mark.timeout(120)
def test_crash_restart_sqlite(tmp_path) -> None:
    lines: list[str] = []
    reports = _crash_cycles().run_cycles(tmp_path, "", cycles=2, clients=8, log=lines.append)
    _check(reports)
    assert all(json.loads(line)["lost"] == 0 for line in lines)


@pytest.mark.timeout(120)
def test_crash_restart_postgres(tmp_path) -> None:
    reason = postgres_unreachable_reason()
    if reason:
        pytest.skip(reason)
    with temporary_postgres_database(prefix="sgalign_crash") as url:
        _check(_crash_cycles().run_cycles(tmp_path, url, cycles=2, clients=8, log=lambda _line: None))
