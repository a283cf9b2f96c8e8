"""The initial schema: maps, sessions, fragments, nodes, edges, embeddings, the change log.

Revision ID: 0001
Revises:
Create Date: 2026-12-14
"""

from __future__ import annotations

import uuid

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

Id = sa.BigInteger().with_variant(sa.Integer, "sqlite")
AUTO = {"sqlite_autoincrement": True}


def upgrade() -> None:
    meta = op.create_table(
        "store_meta",
        sa.Column("key", sa.String(64), primary_key=True),
        sa.Column("value", sa.Text, nullable=False),
    )
    op.bulk_insert(meta, [{"key": "store_id", "value": uuid.uuid4().hex}])
    op.create_table(
        "maps",
        sa.Column("id", Id, primary_key=True, autoincrement=True),
        sa.Column("name", sa.Text, nullable=False, unique=True),
        sa.Column("created_at", sa.Float, nullable=False),
    )
    op.create_table(
        "sessions",
        sa.Column("id", Id, primary_key=True, autoincrement=True),
        sa.Column("map_pk", Id, sa.ForeignKey("maps.id", ondelete="CASCADE"), nullable=False),
        sa.Column("name", sa.Text, nullable=False),
        sa.Column("created_at", sa.Float, nullable=False),
    )
    op.create_index("ux_sessions_map_name", "sessions", ["map_pk", "name"], unique=True)
    op.create_table(
        "fragments",
        sa.Column("id", Id, primary_key=True, autoincrement=True),
        sa.Column("map_pk", Id, sa.ForeignKey("maps.id", ondelete="CASCADE"), nullable=False),
        sa.Column("session_pk", Id, sa.ForeignKey("sessions.id", ondelete="CASCADE"), nullable=False),
        sa.Column("key", sa.Text, nullable=False),
        sa.Column("content_hash", sa.String(128), nullable=False),
        sa.Column("frame", sa.Text, nullable=False),
        sa.Column("timestamp", sa.Float, nullable=False),
        sa.Column("attributes", sa.Text, nullable=False),
        sa.Column("num_nodes", sa.Integer, nullable=False),
        sa.Column("num_edges", sa.Integer, nullable=False),
        sa.Column("model_version", sa.Text, nullable=False),
        sa.Column("seq", sa.BigInteger, nullable=False),
        sa.Column("created_at", sa.Float, nullable=False),
        **AUTO,
    )
    op.create_index(
        "ux_fragments_map_key", "fragments", ["map_pk", "key"], unique=True,
        sqlite_where=sa.text("key <> ''"), postgresql_where=sa.text("key <> ''"),
    )
    op.create_index("ix_fragments_session", "fragments", ["session_pk"])
    op.create_table(
        "nodes",
        sa.Column("id", Id, primary_key=True, autoincrement=True),
        sa.Column("fragment_id", Id, sa.ForeignKey("fragments.id", ondelete="CASCADE"), nullable=False),
        sa.Column("position", sa.Integer, nullable=False),
        sa.Column("key", sa.Text, nullable=False),
        sa.Column("label", sa.Text, nullable=True),
        sa.Column("caption", sa.Text, nullable=True),
        sa.Column("referrals", sa.Text, nullable=False),
        sa.Column("attributes", sa.Text, nullable=False),
        sa.Column("box", sa.LargeBinary, nullable=True),
        sa.Column("num_points", sa.Integer, nullable=False),
        sa.Column("points", sa.LargeBinary, nullable=True),
        sa.Column("colors", sa.LargeBinary, nullable=True),
        sa.Column("num_vertices", sa.Integer, nullable=False),
        sa.Column("mesh_vertices", sa.LargeBinary, nullable=True),
        sa.Column("num_faces", sa.Integer, nullable=False),
        sa.Column("mesh_faces", sa.LargeBinary, nullable=True),
        **AUTO,
    )
    op.create_index("ix_nodes_fragment", "nodes", ["fragment_id", "position"])
    op.create_table(
        "edges",
        sa.Column("id", Id, primary_key=True, autoincrement=True),
        sa.Column("fragment_id", Id, sa.ForeignKey("fragments.id", ondelete="CASCADE"), nullable=False),
        sa.Column("position", sa.Integer, nullable=False),
        sa.Column("source", sa.Integer, nullable=False),
        sa.Column("target", sa.Integer, nullable=False),
        sa.Column("relation", sa.Text, nullable=False),
        **AUTO,
    )
    op.create_index("ix_edges_fragment", "edges", ["fragment_id", "position"])
    op.create_table(
        "embeddings",
        sa.Column("fragment_id", Id, sa.ForeignKey("fragments.id", ondelete="CASCADE"), primary_key=True),
        sa.Column("model_version", sa.String(200), primary_key=True),
        sa.Column("num_nodes", sa.Integer, nullable=False),
        sa.Column("dim", sa.Integer, nullable=False),
        sa.Column("node_ids", sa.LargeBinary, nullable=False),
        sa.Column("vectors", sa.LargeBinary, nullable=False),
        sa.Column("created_at", sa.Float, nullable=False),
    )
    op.create_index("ix_embeddings_version", "embeddings", ["model_version", "fragment_id"])
    op.create_table(
        "changes",
        sa.Column("seq", Id, primary_key=True, autoincrement=True),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("map_name", sa.Text, nullable=False),
        sa.Column("fragment_id", sa.BigInteger, nullable=False),
        sa.Column("model_version", sa.String(200), nullable=True),
        sa.Column("node_ids", sa.LargeBinary, nullable=False),
        sa.Column("created_at", sa.Float, nullable=False),
        **AUTO,
    )


def downgrade() -> None:
    for table in ("changes", "embeddings", "edges", "nodes", "fragments", "sessions", "maps", "store_meta"):
        op.drop_table(table)
