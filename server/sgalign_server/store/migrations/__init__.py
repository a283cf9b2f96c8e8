"""Alembic migrations of the store, run in code by :func:`sgalign_server.store.db.migrate`."""
