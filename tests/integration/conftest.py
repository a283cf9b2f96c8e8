"""Fixtures of the store-backed integration tests: the same test runs on a SQLite file and on the
real PostgreSQL (a fresh database per module, dropped afterwards; skipped with the reason only
when the server is unreachable)."""

from __future__ import annotations

import pytest

from sgalign_server.store import Store
from sgalign_server.store.testing import postgres_unreachable_reason, reset_store, temporary_postgres_database


@pytest.fixture(scope="module")
def pg_url():
    reason = postgres_unreachable_reason()
    if reason:
        pytest.skip(reason)
    with temporary_postgres_database() as url:
        yield url


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def store(request, tmp_path):
    if request.param == "sqlite":
        st = Store.open(Store.sqlite_url(tmp_path))
    else:
        st = Store.open(request.getfixturevalue("pg_url"))
        reset_store(st)
    yield st
    st.close()
