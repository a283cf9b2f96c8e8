"""The token repository: API tokens with a per-map role, stored hashed.

A token's text is ``sgat_<id>_<secret>``: ``id`` (12 hex digits) is public and names the row;
``secret`` is 32 random bytes (:func:`secrets.token_bytes`) in URL-safe base64. The store keeps
the hex sha256 of the secret only; :meth:`TokenRepository.verify` hashes the presented secret and
compares the digests with :func:`hmac.compare_digest` (constant time), so neither a database dump
nor response timing reveals a usable token. A token grants one role on one map, or on every map
when its map is ``"*"``. Revoked tokens stay listed (with their revocation time) and never verify.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import re
import secrets
import time
from dataclasses import dataclass
from enum import IntEnum

from sqlalchemy import Engine, func, select, update
from sqlalchemy.orm import Session

from sgalign_server.store.errors import NotFound
from sgalign_server.store.token_models import TokenRow

PREFIX = "sgat"
ALL_MAPS = "*"
_TOKEN_RE = re.compile(r"^sgat_([0-9a-f]{12})_([A-Za-z0-9_-]{43})$")


class Role(IntEnum):
    """Roles, ordered: each one may do everything the ones below it may."""

    reader = 1
    writer = 2
    admin = 3

    @classmethod
    def parse(cls, text: str) -> "Role":
        try:
            return cls[text]
        except KeyError:
            raise ValueError(f"role: {text!r} is not one of {', '.join(r.name for r in cls)}") from None


@dataclass(frozen=True)
class TokenInfo:
    """What the store knows of a token (never its secret)."""

    token_id: str
    map_id: str  # a map name, or "*" for every map
    role: Role
    label: str
    created_at: float
    revoked_at: float | None

    @property
    def active(self) -> bool:
        return self.revoked_at is None

    def may(self, role: Role, map_id: str) -> bool:
        """Whether this token grants at least ``role`` on ``map_id``."""
        return self.active and self.role >= role and self.map_id in (ALL_MAPS, map_id)


@dataclass(frozen=True)
class NewToken:
    """A created token: ``text`` is the only copy of the secret (show it once)."""

    info: TokenInfo
    text: str


def hash_secret(secret: str) -> str:
    """Hex sha256 of a token's secret part."""
    return hashlib.sha256(secret.encode("ascii")).hexdigest()


def parse_token(text: str) -> tuple[str, str] | None:
    """(id, secret) of a well-formed token text, else None."""
    m = _TOKEN_RE.match(text or "")
    return (m.group(1), m.group(2)) if m else None


def _info(row: TokenRow) -> TokenInfo:
    return TokenInfo(row.id, row.map_id, Role.parse(row.role), row.label or "", float(row.created_at),
                     None if row.revoked_at is None else float(row.revoked_at))


def _check_map(map_id: str) -> str:
    if not isinstance(map_id, str) or not map_id.strip():
        raise ValueError("map: must not be empty (a map name, or '*' for every map)")
    if len(map_id) > 2000 or "\x00" in map_id:
        raise ValueError("map: longer than 2000 characters or contains NUL")
    return map_id


class TokenRepository:
    """Create, list, verify and revoke tokens on the store's engine (the ``api_tokens`` table,
    created by the store's migrations). Thread-safe: each call has its own session."""

    def __init__(self, engine: Engine):
        self._engine = engine

    def create(self, map_id: str, role: Role | str, label: str = "") -> NewToken:
        role = role if isinstance(role, Role) else Role.parse(role)
        map_id = _check_map(map_id)
        token_id = secrets.token_hex(6)
        secret = base64.urlsafe_b64encode(secrets.token_bytes(32)).rstrip(b"=").decode("ascii")
        row = TokenRow(id=token_id, secret_sha256=hash_secret(secret), map_id=map_id, role=role.name,
                       label=str(label), created_at=time.time(), revoked_at=None)
        with Session(self._engine) as s, s.begin():
            s.add(row)
            s.flush()
            info = _info(row)
        return NewToken(info, f"{PREFIX}_{token_id}_{secret}")

    def list(self, map_id: str | None = None, *, include_revoked: bool = True) -> list[TokenInfo]:
        """Tokens by creation time (optionally of one map)."""
        q = select(TokenRow).order_by(TokenRow.created_at, TokenRow.id)
        if map_id is not None:
            q = q.where(TokenRow.map_id == map_id)
        if not include_revoked:
            q = q.where(TokenRow.revoked_at.is_(None))
        with Session(self._engine) as s:
            return [_info(r) for r in s.scalars(q)]

    def revoke(self, token_id: str) -> TokenInfo:
        """Revoke a token (idempotent: a revoked token keeps its first revocation time)."""
        with Session(self._engine) as s, s.begin():
            s.execute(update(TokenRow).where(TokenRow.id == token_id, TokenRow.revoked_at.is_(None))
                      .values(revoked_at=time.time()))
            row = s.get(TokenRow, token_id)
            if row is None:
                raise NotFound(f"token: no token {token_id!r}")
            return _info(row)

    def verify(self, text: str) -> TokenInfo | None:
        """The active token ``text`` names, or None (malformed, unknown, wrong secret, revoked)."""
        parsed = parse_token(text)
        if parsed is None:
            return None
        token_id, secret = parsed
        with Session(self._engine) as s:
            row = s.get(TokenRow, token_id)
            stored = row.secret_sha256 if row is not None else "0" * 64
            ok = hmac.compare_digest(hash_secret(secret), stored)  # compared even for unknown ids
            if row is None or not ok or row.revoked_at is not None:
                return None
            return _info(row)

    def any_active(self) -> bool:
        """Whether at least one unrevoked token exists (then the server requires tokens)."""
        with Session(self._engine) as s:
            return bool(s.scalar(select(func.count()).select_from(TokenRow).where(TokenRow.revoked_at.is_(None))))


__all__ = ["ALL_MAPS", "NewToken", "Role", "TokenInfo", "TokenRepository", "hash_secret", "parse_token"]
