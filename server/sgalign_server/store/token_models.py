"""The ``api_tokens`` table (SQLAlchemy 2 ORM); created by migration ``0002_tokens``.

A token is shown to its owner once, as ``sgat_<id>_<secret>``; the store keeps only the public
``id`` and the hex sha256 of the secret (32 random bytes), never the secret itself.
"""

from __future__ import annotations

from sqlalchemy import Float, Index, String, Text
from sqlalchemy.orm import Mapped, mapped_column

from sgalign_server.store.models import Base


class TokenRow(Base):
    __tablename__ = "api_tokens"
    __table_args__ = (Index("ix_api_tokens_map", "map_id"),)
    id: Mapped[str] = mapped_column(String(32), primary_key=True)  # public, in the token's text
    secret_sha256: Mapped[str] = mapped_column(String(64))  # hex sha256 of the 32-byte secret
    map_id: Mapped[str] = mapped_column(Text)  # the map it grants, or "*" for every map
    role: Mapped[str] = mapped_column(String(16))  # "reader" | "writer" | "admin"
    label: Mapped[str] = mapped_column(Text, default="")  # free text for the operator
    created_at: Mapped[float] = mapped_column(Float)
    revoked_at: Mapped[float | None] = mapped_column(Float, nullable=True)
