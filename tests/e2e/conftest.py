"""Fixtures of the map-server end-to-end tests (helpers in map_fixtures.py): a server on port 0
over SQLite in tmp_path, and a fresh database on the local PostgreSQL."""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Iterator

import pytest

from map_fixtures import PG_URL, Running, running_server, sqlite_settings


@pytest.fixture(scope="session")
def baseline_encoder():
    from sgalign_server.matching.baseline import BaselineEncoder

    return BaselineEncoder()


@pytest.fixture
def server(tmp_path: Path, baseline_encoder) -> Iterator[Running]:  # noqa: ANN001
    with running_server(sqlite_settings(tmp_path / "data"), baseline_encoder) as r:
        yield r


@pytest.fixture
def postgres_url() -> Iterator[str]:
    """A fresh database on the local PostgreSQL for this test, dropped afterwards."""
    sqlalchemy = pytest.importorskip("sqlalchemy")
    admin = sqlalchemy.create_engine(PG_URL, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as c:
            c.exec_driver_sql("SELECT 1")
    except Exception as e:  # noqa: BLE001 - any connection failure means: not here
        admin.dispose()
        pytest.skip(f"PostgreSQL not reachable at {PG_URL}: {type(e).__name__}: {str(e).splitlines()[0]}")
    name = f"sgalign_e2e_{uuid.uuid4().hex[:12]}"
    with admin.connect() as c:
        c.exec_driver_sql(f'CREATE DATABASE "{name}"')
    try:
        yield PG_URL.rsplit("/", 1)[0] + "/" + name
    finally:
        with admin.connect() as c:
            c.exec_driver_sql(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        admin.dispose()
