"""Alembic environment: runs on the connection :func:`sgalign_server.store.db.migrate` passes in
``config.attributes["connection"]`` (online only; the store never migrates from an .ini)."""

from __future__ import annotations

from alembic import context

from sgalign_server.store.models import Base

config = context.config
connection = config.attributes.get("connection")
if connection is None:
    raise RuntimeError("migrations run through sgalign_server.store.db.migrate(engine)")

context.configure(
    connection=connection,
    target_metadata=Base.metadata,
    render_as_batch=connection.dialect.name == "sqlite",  # SQLite cannot ALTER most things
    transaction_per_migration=True,
)
with context.begin_transaction():
    context.run_migrations()
