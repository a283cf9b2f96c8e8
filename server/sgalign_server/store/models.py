"""The tables (SQLAlchemy 2 typed ORM). Migrations in ``migrations/versions`` create exactly these.

Arrays are stored compactly as little-endian blobs with their row counts beside them: point
clouds and mesh vertices float32 (N, 3), colours uint8 (N, 3), faces int32 (F, 3), boxes float64
(7,) = centre, size, yaw (float64 so a Box round-trips bit for bit). Embeddings are stored one row
per (fragment, model version): float32 (num_nodes, dim) in node order, with the global node ids
int64 (num_nodes,) beside them, so a rebuild reads a few thousand rows, not a million.

The change log (``changes``) is the index's source: every write appends one row in the same
transaction; its ``seq`` is the monotonic sequence number the index records as applied.
"""

from __future__ import annotations

from sqlalchemy import BigInteger, Float, ForeignKey, Index, Integer, LargeBinary, String, Text, text
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

#: BIGINT on PostgreSQL, INTEGER (the rowid alias, so it autoincrements) on SQLite.
Id = BigInteger().with_variant(Integer, "sqlite")

#: SQLite's AUTOINCREMENT: without it a deleted highest rowid is handed out again, so a stale
#: node id or sequence number could name a different row.
NEVER_REUSE_IDS = {"sqlite_autoincrement": True}


class Base(DeclarativeBase):
    pass


class MetaRow(Base):
    """Key/value facts about the store itself, e.g. ``store_id``: a UUID made when the schema is
    created, so an index snapshot made from another database is never replayed onto this one."""

    __tablename__ = "store_meta"
    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(Text)


class MapRow(Base):
    __tablename__ = "maps"
    id: Mapped[int] = mapped_column(Id, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(Text, unique=True)
    created_at: Mapped[float] = mapped_column(Float)


class SessionRow(Base):
    __tablename__ = "sessions"
    __table_args__ = (Index("ux_sessions_map_name", "map_pk", "name", unique=True),)
    id: Mapped[int] = mapped_column(Id, primary_key=True, autoincrement=True)
    map_pk: Mapped[int] = mapped_column(Id, ForeignKey("maps.id", ondelete="CASCADE"))
    name: Mapped[str] = mapped_column(Text)
    created_at: Mapped[float] = mapped_column(Float)


class FragmentRow(Base):
    __tablename__ = "fragments"
    __table_args__ = (
        # The idempotency key: unique per map when given; "" means "no key".
        Index(
            "ux_fragments_map_key", "map_pk", "key", unique=True,
            sqlite_where=text("key <> ''"), postgresql_where=text("key <> ''"),
        ),
        Index("ix_fragments_session", "session_pk"),
        NEVER_REUSE_IDS,
    )
    id: Mapped[int] = mapped_column(Id, primary_key=True, autoincrement=True)
    map_pk: Mapped[int] = mapped_column(Id, ForeignKey("maps.id", ondelete="CASCADE"))
    session_pk: Mapped[int] = mapped_column(Id, ForeignKey("sessions.id", ondelete="CASCADE"))
    key: Mapped[str] = mapped_column(Text)
    content_hash: Mapped[str] = mapped_column(String(128))
    frame: Mapped[str] = mapped_column(Text)
    timestamp: Mapped[float] = mapped_column(Float)
    attributes: Mapped[str] = mapped_column(Text)  # JSON object of strings
    num_nodes: Mapped[int] = mapped_column(Integer)
    num_edges: Mapped[int] = mapped_column(Integer)
    model_version: Mapped[str] = mapped_column(Text)  # the version of its latest embeddings
    seq: Mapped[int] = mapped_column(BigInteger)  # the change that created it
    created_at: Mapped[float] = mapped_column(Float)


class NodeRow(Base):
    __tablename__ = "nodes"
    __table_args__ = (Index("ix_nodes_fragment", "fragment_id", "position"), NEVER_REUSE_IDS)
    id: Mapped[int] = mapped_column(Id, primary_key=True, autoincrement=True)  # the global node id
    fragment_id: Mapped[int] = mapped_column(Id, ForeignKey("fragments.id", ondelete="CASCADE"))
    position: Mapped[int] = mapped_column(Integer)  # index in Fragment.nodes
    key: Mapped[str] = mapped_column(Text)  # the client's node id
    label: Mapped[str | None] = mapped_column(Text, nullable=True)
    caption: Mapped[str | None] = mapped_column(Text, nullable=True)
    referrals: Mapped[str] = mapped_column(Text)  # JSON list of strings
    attributes: Mapped[str] = mapped_column(Text)  # JSON object of strings
    box: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)  # float64 (7,)
    num_points: Mapped[int] = mapped_column(Integer, default=0)
    points: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)  # float32 (num_points, 3)
    colors: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)  # uint8 (num_points, 3)
    num_vertices: Mapped[int] = mapped_column(Integer, default=0)
    mesh_vertices: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)  # float32 (V, 3)
    num_faces: Mapped[int] = mapped_column(Integer, default=0)
    mesh_faces: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)  # int32 (F, 3)


class EdgeRow(Base):
    __tablename__ = "edges"
    __table_args__ = (Index("ix_edges_fragment", "fragment_id", "position"), NEVER_REUSE_IDS)
    id: Mapped[int] = mapped_column(Id, primary_key=True, autoincrement=True)
    fragment_id: Mapped[int] = mapped_column(Id, ForeignKey("fragments.id", ondelete="CASCADE"))
    position: Mapped[int] = mapped_column(Integer)  # index in Fragment.edges
    source: Mapped[int] = mapped_column(Integer)  # position of the source node
    target: Mapped[int] = mapped_column(Integer)  # position of the target node
    relation: Mapped[str] = mapped_column(Text)


class EmbeddingRow(Base):
    __tablename__ = "embeddings"
    __table_args__ = (Index("ix_embeddings_version", "model_version", "fragment_id"),)
    fragment_id: Mapped[int] = mapped_column(Id, ForeignKey("fragments.id", ondelete="CASCADE"), primary_key=True)
    model_version: Mapped[str] = mapped_column(String(200), primary_key=True)
    num_nodes: Mapped[int] = mapped_column(Integer)
    dim: Mapped[int] = mapped_column(Integer)
    node_ids: Mapped[bytes] = mapped_column(LargeBinary)  # int64 (num_nodes,)
    vectors: Mapped[bytes] = mapped_column(LargeBinary)  # float32 (num_nodes, dim), L2-normalised
    created_at: Mapped[float] = mapped_column(Float)


class ChangeRow(Base):
    """One row per write, in the write's transaction. ``fragment_id`` is no foreign key: a delete's
    row outlives its fragment (it is the tombstone an index replays)."""

    __tablename__ = "changes"
    __table_args__ = (NEVER_REUSE_IDS,)
    seq: Mapped[int] = mapped_column(Id, primary_key=True, autoincrement=True)
    kind: Mapped[str] = mapped_column(String(16))  # "add" | "delete"
    map_name: Mapped[str] = mapped_column(Text)
    fragment_id: Mapped[int] = mapped_column(BigInteger)
    model_version: Mapped[str | None] = mapped_column(String(200), nullable=True)  # adds only
    node_ids: Mapped[bytes] = mapped_column(LargeBinary)  # int64 (n,)
    created_at: Mapped[float] = mapped_column(Float)


class MergeRecordRow(Base):
    """What merging one fragment into its map decided (sgalign_server/merge_records.py): a cache
    of decisions, so a restart replays them instead of verifying every pair again. ``order`` is
    the fragment's place in its map's merge order; a record whose ``fingerprint`` is not the
    server's is ignored (and overwritten when the fragment is merged again)."""

    __tablename__ = "merge_records"
    fragment_id: Mapped[int] = mapped_column(Id, ForeignKey("fragments.id", ondelete="CASCADE"), primary_key=True)
    merge_order: Mapped[int] = mapped_column(BigInteger)
    fingerprint: Mapped[str] = mapped_column(String(64))
    payload: Mapped[bytes] = mapped_column(LargeBinary)  # JSON: the links the merge made
    created_at: Mapped[float] = mapped_column(Float)
