"""The token repository on the real store (SQLite file, and the local PostgreSQL when reachable):
secrets are stored only as sha256, verify/revoke/list behave, and the CLI shows a secret once."""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
from pathlib import Path
from typing import Iterator

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from sgalign_server.store.db import make_engine, migrate, sqlite_url
from sgalign_server.store.errors import NotFound
from sgalign_server.store.token_models import TokenRow
from sgalign_server.store.tokens import Role, TokenRepository, hash_secret, parse_token


@pytest.fixture(params=["sqlite", "postgresql"])
def engine(request, tmp_path: Path) -> Iterator:  # noqa: ANN001
    if request.param == "sqlite":
        eng = make_engine(sqlite_url(tmp_path))
        migrate(eng)
        yield eng
        eng.dispose()
        return
    from sgalign_server.store.testing import postgres_unreachable_reason, temporary_postgres_database

    reason = postgres_unreachable_reason()
    if reason:
        pytest.skip(reason)
    with temporary_postgres_database(prefix="sgalign_tokens") as url:
        eng = make_engine(url)
        migrate(eng)
        yield eng
        eng.dispose()


def test_the_store_keeps_only_the_hash(engine) -> None:  # noqa: ANN001
    repo = TokenRepository(engine)
    new = repo.create("lab", "writer", "robot 1")
    token_id, secret = parse_token(new.text)
    assert token_id == new.info.token_id and len(secret) == 43  # 32 random bytes, base64url
    with Session(engine) as s:
        row = s.scalars(select(TokenRow)).one()
        columns = [str(getattr(row, c.name)) for c in TokenRow.__table__.columns]
    assert row.secret_sha256 == hashlib.sha256(secret.encode()).hexdigest() == hash_secret(secret)
    assert not any(secret in value for value in columns)
    assert (row.map_id, row.role, row.label, row.revoked_at) == ("lab", "writer", "robot 1", None)


def test_verify(engine) -> None:  # noqa: ANN001
    repo = TokenRepository(engine)
    new = repo.create("lab", Role.reader)
    info = repo.verify(new.text)
    assert info is not None and info.role is Role.reader and info.map_id == "lab" and info.active
    token_id, secret = parse_token(new.text)
    flipped = secret[:-1] + ("A" if secret[-1] != "A" else "B")
    other = repo.create("lab", "admin")
    for bad in (f"sgat_{token_id}_{flipped}", f"sgat_{'0' * 12}_{secret}", f"sgat_{other.info.token_id}_{secret}",
                "", "sgat_", new.text + "x", new.text.upper(), "Bearer " + new.text, "x" * 5000):
        assert repo.verify(bad) is None, bad


def test_revoke_list_and_any_active(engine) -> None:  # noqa: ANN001
    repo = TokenRepository(engine)
    assert not repo.any_active() and repo.list() == []
    a, b = repo.create("lab", "reader"), repo.create("*", "admin")
    assert repo.any_active()
    assert [t.token_id for t in repo.list()] == [a.info.token_id, b.info.token_id]
    assert [t.token_id for t in repo.list("lab")] == [a.info.token_id]
    first = repo.revoke(a.info.token_id)
    assert first.revoked_at is not None and not first.active
    assert repo.revoke(a.info.token_id).revoked_at == first.revoked_at  # idempotent
    assert repo.verify(a.text) is None and repo.verify(b.text) is not None
    assert [t.token_id for t in repo.list(include_revoked=False)] == [b.info.token_id]
    repo.revoke(b.info.token_id)
    assert not repo.any_active()
    with pytest.raises(NotFound, match="token"):
        repo.revoke("ffffffffffff")


def test_roles_and_grants(engine) -> None:  # noqa: ANN001
    repo = TokenRepository(engine)
    assert Role.reader < Role.writer < Role.admin
    writer = repo.create("lab", "writer").info
    assert writer.may(Role.reader, "lab") and writer.may(Role.writer, "lab")
    assert not writer.may(Role.admin, "lab") and not writer.may(Role.reader, "other")
    everywhere = repo.create("*", "reader").info
    assert everywhere.may(Role.reader, "any map") and not everywhere.may(Role.writer, "lab")
    for bad in (("", "reader"), ("lab", "owner"), ("lab", "")):
        with pytest.raises(ValueError, match="map|role"):
            repo.create(*bad)


def _cli(*argv: str) -> str:
    from sgalign_server.cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["token", *argv]) == 0
    return out.getvalue()


def test_token_cli(tmp_path: Path) -> None:
    created = json.loads(_cli("create", "--map", "lab", "--role", "writer", "--label", "r1", "--data-dir",
                              str(tmp_path), "--json"))
    text = created["token"]
    plain = _cli("create", "--map", "lab", "--role", "reader", "--data-dir", str(tmp_path))
    assert plain.splitlines()[0].startswith("sgat_")
    listed = _cli("list", "--data-dir", str(tmp_path), "--json")
    assert text not in listed and parse_token(text)[1] not in listed  # secrets are never listed
    rows = json.loads(listed)
    assert [(r["map"], r["role"], r["label"], r["revoked"]) for r in rows] == [("lab", "writer", "r1", None),
                                                                                ("lab", "reader", "", None)]
    assert "revoked" in _cli("revoke", created["id"], "--data-dir", str(tmp_path))
    engine = make_engine(sqlite_url(tmp_path))
    assert TokenRepository(engine).verify(text) is None
    engine.dispose()
    table = _cli("list", "--data-dir", str(tmp_path))
    assert created["id"] in table and "writer" in table


def test_migration_0002_matches_the_token_model(engine) -> None:  # noqa: ANN001
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    with engine.connect() as conn:
        diffs = compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True}), TokenRow.metadata)

    def touches_tokens(diff) -> bool:  # noqa: ANN001
        items = diff if isinstance(diff, list) else [diff]
        return any("api_tokens" in repr(item) for item in items)

    assert [d for d in diffs if touches_tokens(d)] == []
