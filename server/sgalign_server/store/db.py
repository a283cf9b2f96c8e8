"""Engines and migrations. Nothing here runs at import: :func:`make_engine` builds an engine
when the composition root asks for one.

SQLite (the embedded default) is a file opened in WAL mode with ``synchronous=FULL`` (a
committed transaction survives power loss) and foreign keys on; every connection gets these
pragmas in its connect event. Writers open their transaction with ``BEGIN IMMEDIATE`` so two
writers queue on the database lock up front instead of failing with "database is locked" when
one upgrades a read lock. PostgreSQL is used by URL (``postgresql+psycopg://...``).
"""

from __future__ import annotations

import os
from pathlib import Path

from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.engine import Connection, make_url

from sgalign_server.store.errors import StoreError

MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"

#: Execution option a connection carries when it will write (see :func:`write_connection`).
WRITE_OPTION = "sgalign_write"

#: pg_advisory_xact_lock key that orders sequence numbers with commits (see repository.py).
SEQ_LOCK_KEY = 0x5367_416C_6967_6E01  # "SgAlign" + 1
#: pg_advisory_lock key held while migrating, so replicas starting together migrate once.
MIGRATE_LOCK_KEY = 0x5367_416C_6967_6E02

SQLITE_BUSY_TIMEOUT_S = 60.0


def sqlite_url(data_dir: str | os.PathLike) -> str:
    """The URL of the embedded store in ``data_dir`` (the file ``sgalign.db``)."""
    return f"sqlite:///{Path(data_dir).resolve() / 'sgalign.db'}"


def _install_sqlite_events(engine: Engine) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn, _record) -> None:  # noqa: ANN001
        dbapi_conn.isolation_level = None  # we emit BEGIN ourselves (below)
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA synchronous=FULL")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute(f"PRAGMA busy_timeout={int(SQLITE_BUSY_TIMEOUT_S * 1000)}")
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Connection) -> None:
        conn.exec_driver_sql("BEGIN IMMEDIATE" if conn.get_execution_options().get(WRITE_OPTION) else "BEGIN")


def make_engine(url: str, *, create: bool = True) -> Engine:
    """An engine for ``url`` (``sqlite:///path`` or ``postgresql+psycopg://...``).

    With ``create=False`` a missing SQLite file is an error instead of a new empty store.
    """
    try:
        parsed = make_url(url)
    except Exception as exc:  # noqa: BLE001 - any parse failure is a bad URL
        raise StoreError(f"db: cannot parse database URL {url!r}: {exc}") from exc
    backend = parsed.get_backend_name()
    if backend == "sqlite":
        db = parsed.database
        if not db or db == ":memory:":
            raise StoreError("db: the SQLite store needs a file (an in-memory database is not durable)")
        path = Path(db)
        if not path.exists():
            if not create:
                raise StoreError(f"db: no store at {path} (create=False)")
            path.parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            parsed, connect_args={"timeout": SQLITE_BUSY_TIMEOUT_S, "check_same_thread": False},
            pool_size=8, max_overflow=16,
        )
        _install_sqlite_events(engine)
        return engine
    if backend == "postgresql":
        return create_engine(parsed, pool_pre_ping=True, pool_size=8, max_overflow=16)
    raise StoreError(f"db: unsupported database {backend!r} (use sqlite:/// or postgresql+psycopg://)")


def write_connection(engine: Engine) -> Connection:
    """A connection whose transactions are write transactions (``BEGIN IMMEDIATE`` on SQLite)."""
    return engine.connect().execution_options(**{WRITE_OPTION: True})


def take_seq_lock(conn: Connection) -> None:
    """Serialise sequence allocation with commit on PostgreSQL (a no-op on SQLite, whose writers
    are already serialised by ``BEGIN IMMEDIATE``). Held until the transaction ends."""
    if conn.dialect.name == "postgresql":
        conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": SEQ_LOCK_KEY})


def _alembic_config():  # noqa: ANN202 - an alembic.config.Config
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    return cfg


def migrate(engine: Engine, revision: str = "head", *, down: bool = False) -> None:
    """Upgrade the schema to ``revision`` with Alembic, configured in code (no alembic.ini);
    ``down``: downgrade to it instead (backup.restore, into an empty store only)."""
    from alembic import command

    cfg = _alembic_config()
    with write_connection(engine) as conn:
        if conn.dialect.name == "postgresql":
            conn.execute(text("SELECT pg_advisory_lock(:k)"), {"k": MIGRATE_LOCK_KEY})
            conn.commit()
        try:
            cfg.attributes["connection"] = conn
            (command.downgrade if down else command.upgrade)(cfg, revision)
            conn.commit()
        finally:
            if conn.dialect.name == "postgresql":
                conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": MIGRATE_LOCK_KEY})
                conn.commit()


def schema_revisions() -> list[str]:
    """Every schema revision this code knows, oldest first (the last one is the head)."""
    from alembic.script import ScriptDirectory

    return [r.revision for r in reversed(list(ScriptDirectory.from_config(_alembic_config()).walk_revisions()))]


def current_revision(conn: Connection) -> str:
    """The schema revision of the database behind ``conn``; "" when it has none (a new database)."""
    from sqlalchemy import inspect

    if not inspect(conn).has_table("alembic_version"):
        return ""
    return str(conn.execute(text("SELECT version_num FROM alembic_version")).scalar() or "")
