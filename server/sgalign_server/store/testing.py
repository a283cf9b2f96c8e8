"""Throwaway PostgreSQL databases for tests and benchmarks (no effect unless called)."""

from __future__ import annotations

import os
import uuid
from contextlib import contextmanager
from typing import Iterator

from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

#: The PostgreSQL server the tests use; override with $SGALIGN_TEST_PG_URL.
DEFAULT_PG_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"


def pg_base_url() -> str:
    return os.environ.get("SGALIGN_TEST_PG_URL", DEFAULT_PG_URL)


def postgres_unreachable_reason(url: str | None = None) -> str | None:
    """None when the server answers, else why not (for ``pytest.skip``)."""
    url = url or pg_base_url()
    try:
        engine = create_engine(url, connect_args={"connect_timeout": 3})
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        engine.dispose()
    except Exception as exc:  # noqa: BLE001 - any failure means "not reachable"
        return f"PostgreSQL not reachable at {make_url(url).render_as_string(hide_password=True)}: {exc.__class__.__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    return None


@contextmanager
def temporary_postgres_database(url: str | None = None, prefix: str = "sgalign_test") -> Iterator[str]:
    """Create a fresh database on the server of ``url``, yield its URL, drop it afterwards."""
    base = make_url(url or pg_base_url())
    name = f"{prefix}_{uuid.uuid4().hex[:12]}"
    admin = create_engine(base, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
        yield base.set(database=name).render_as_string(hide_password=False)
    finally:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


def reset_store(store) -> None:  # noqa: ANN001 - a Store; kept untyped to avoid an import cycle
    """Empty every table of a store (keeps the schema and its store id). Tests only."""
    from sgalign_server.store.models import Base

    tables = [t.name for t in reversed(Base.metadata.sorted_tables) if t.name != "store_meta"]
    with store.engine.begin() as conn:
        if store.dialect == "postgresql":
            conn.execute(text(f"TRUNCATE {', '.join(tables)} RESTART IDENTITY CASCADE"))
        else:
            for name in tables:
                conn.execute(text(f"DELETE FROM {name}"))
