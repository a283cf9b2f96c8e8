"""Backups: a consistent, portable archive of the store (and the index snapshot), and restore.

The archive is a gzip'ed tar:

* ``manifest.json``: format, schema revision (Alembic head), store id, last sequence number,
  row counts and sha256 of every table file, whether an index snapshot is included;
* ``tables/<name>.jsonl``: every row of each of our tables as one JSON object (binary columns as
  ``{"$b64": ...}``), written in one read transaction: ``REPEATABLE READ`` on PostgreSQL, one
  WAL read transaction on SQLite, so the dump is one consistent state of the whole store while
  the server keeps serving. A logical dump (not SQLite's page copy or ``pg_dump``) is portable
  across backends: a SQLite backup restores into PostgreSQL and back.
* ``index.faiss``: the index snapshot, copied *before* the dump transaction opens, so it never
  holds a change the dump lacks; after a restore the server loads it and replays the newer rows
  (or rebuilds, e.g. when none was included).

Restore goes into an empty store, keeping the archive's store id so the carried snapshot is
accepted, and moves each id counter past every id the original ever handed out (the manifest's
``id_high``, read from SQLite's ``sqlite_sequence`` or PostgreSQL's sequences, and the ids the
change log names): a deleted fragment's id is never handed out again, so replaying an index
snapshot's older changes cannot file a new fragment's vectors under a deleted one's map. The
store is first brought to the archive's schema revision, the rows go in as they were dumped, and then it is migrated to this
server's head: an archive written by an older server version restores into a newer one, its rows
upgraded by the same migrations a live store would run. An archive of a newer revision than this
code knows is refused.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import shutil
import tarfile
import tempfile
import time
import zlib
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from sqlalchemy import MetaData, Table, func, insert, inspect, select, text

FORMAT = "sgalign.backup/1"
_BATCH = 1000


@dataclass(frozen=True)
class BackupInfo:
    """What an archive holds (its manifest)."""

    path: Path
    revision: str
    store_id: str
    last_seq: int
    rows: dict[str, int]
    has_index: bool
    created_at: float


def _model_tables() -> list[Table]:
    """This code's tables (its models, at the schema head), in foreign-key order."""
    from sgalign_server.store import token_models  # noqa: F401 - registers api_tokens on Base
    from sgalign_server.store.models import Base

    return list(Base.metadata.sorted_tables)


def _tables(conn) -> list[Table]:  # noqa: ANN001 - a Connection
    """Our tables as the database behind ``conn`` has them (reflected: the columns of its schema
    revision, which may be older than this code's models), in foreign-key order."""
    present = sorted({t.name for t in _model_tables()} & set(inspect(conn).get_table_names()))
    meta = MetaData()
    meta.reflect(bind=conn, only=present)
    return list(meta.sorted_tables)


def _counted(present) -> list[tuple[str, str]]:  # noqa: ANN001 - table names
    """(table, column) of this code's autoincrement primary keys, of the tables ``present``."""
    return [(t.name, c.name) for t in _model_tables() if t.name in present
            for c in t.primary_key.columns if c.autoincrement is True]


def _id_counters(conn, present) -> dict[str, int]:  # noqa: ANN001 - a Connection, table names
    """The highest id each counter has handed out (deleted rows' included): SQLite's
    ``sqlite_sequence``, PostgreSQL's sequences."""
    if conn.dialect.name == "sqlite":
        if conn.scalar(text("SELECT COUNT(*) FROM sqlite_master WHERE name = 'sqlite_sequence'")) == 0:
            return {}  # created with the first AUTOINCREMENT table
        return {str(name): int(seq) for name, seq in conn.execute(text("SELECT name, seq FROM sqlite_sequence"))}
    high = {}
    for table, column in _counted(present):
        seq = conn.scalar(text(f"SELECT pg_get_serial_sequence('{table}', '{column}')"))
        if seq:
            last, called = conn.execute(text(f"SELECT last_value, is_called FROM {seq}")).one()
            high[table] = int(last) if called else int(last) - 1
    return high


def _advance_counters(conn, id_high: dict[str, int]) -> None:  # noqa: ANN001 - a Connection
    """Move every id counter past the restored rows, the archive's ``id_high`` and the ids its
    change log names (an archive of before ``id_high`` carries the deleted fragments' and nodes'
    ids there only)."""
    from sgalign_server.store import codec
    from sgalign_server.store.models import ChangeRow

    high = dict(id_high)
    logged_fragment, logged_node = 0, 0
    for fragment_id, blob in conn.execute(select(ChangeRow.fragment_id, ChangeRow.node_ids)):
        logged_fragment = max(logged_fragment, int(fragment_id))
        ids = codec.ids_from_blob(blob)
        if len(ids):
            logged_node = max(logged_node, int(ids.max()))
    high["fragments"] = max(high.get("fragments", 0), logged_fragment)
    high["nodes"] = max(high.get("nodes", 0), logged_node)
    for table, column in _counted(set(inspect(conn).get_table_names())):
        top = max(int(high.get(table, 0)), int(conn.scalar(text(f"SELECT COALESCE(MAX({column}), 0) FROM {table}"))))
        if conn.dialect.name == "postgresql":
            conn.execute(text(f"SELECT setval(pg_get_serial_sequence('{table}', '{column}'), {top + 1}, false)"))
        elif top > 0:  # SQLite: AUTOINCREMENT hands out max(sqlite_sequence.seq, MAX(rowid)) + 1
            row = {"s": top, "t": table}
            if conn.execute(text("UPDATE sqlite_sequence SET seq = :s WHERE name = :t"), row).rowcount == 0:
                conn.execute(text("INSERT INTO sqlite_sequence (name, seq) VALUES (:t, :s)"), row)


def _encode(value: object) -> object:
    if isinstance(value, (bytes, bytearray, memoryview)):
        return {"$b64": base64.b64encode(bytes(value)).decode("ascii")}
    return value


def _decode(value: object) -> object:
    if isinstance(value, dict) and "$b64" in value:
        return base64.b64decode(value["$b64"])
    return value


def backup(db_url: str, out: str | Path, snapshot_path: str | Path | None = None) -> BackupInfo:
    """Write a consistent archive of the store at ``db_url`` (and the snapshot, when it exists)."""
    from sgalign_server.store.db import current_revision, make_engine

    out = Path(out)
    if out.is_dir():
        raise ValueError(f"--out: {out} is a directory; name the archive file to write")
    engine = make_engine(db_url, create=False)
    try:
        with tempfile.TemporaryDirectory(prefix="sgalign-backup-") as tmp_dir:
            tmp = Path(tmp_dir)
            has_index = False
            if snapshot_path is not None and Path(snapshot_path).exists():
                shutil.copyfile(snapshot_path, tmp / "index.faiss")  # before the dump: never ahead of it
                has_index = True
            conn = engine.connect()
            if engine.dialect.name == "postgresql":
                conn = conn.execution_options(isolation_level="REPEATABLE READ")
            rows, digests = {}, {}
            with conn, conn.begin():
                revision = current_revision(conn)
                from sgalign_server.store.models import ChangeRow, MetaRow

                last_seq = int(conn.execute(select(func.coalesce(func.max(ChangeRow.seq), 0))).scalar())
                store_id = conn.execute(select(MetaRow.value).where(MetaRow.key == "store_id")).scalar() or ""
                tables = _tables(conn)
                id_high = _id_counters(conn, {t.name for t in tables})
                for table in tables:
                    path = tmp / f"{table.name}.jsonl"
                    digest, n = hashlib.sha256(), 0
                    order = list(table.primary_key.columns)
                    with open(path, "w", encoding="utf-8") as f:
                        for row in conn.execute(select(table).order_by(*order)).mappings():
                            line = json.dumps({k: _encode(v) for k, v in row.items()}, separators=(",", ":")) + "\n"
                            f.write(line)
                            digest.update(line.encode())
                            n += 1
                    rows[table.name], digests[table.name] = n, digest.hexdigest()
            manifest = {"format": FORMAT, "revision": revision, "store_id": store_id, "last_seq": last_seq,
                        "rows": rows, "sha256": digests, "has_index": has_index, "created_at": time.time(),
                        "id_high": id_high,
                        "source_dialect": engine.dialect.name}
            out.parent.mkdir(parents=True, exist_ok=True)
            partial = out.with_name(out.name + ".partial")
            try:
                with tarfile.open(partial, "w:gz") as tar:
                    data = json.dumps(manifest, indent=1).encode()
                    member = tarfile.TarInfo("manifest.json")
                    member.size, member.mtime = len(data), int(time.time())
                    tar.addfile(member, io.BytesIO(data))
                    for table in tables:
                        tar.add(tmp / f"{table.name}.jsonl", arcname=f"tables/{table.name}.jsonl")
                    if has_index:
                        tar.add(tmp / "index.faiss", arcname="index.faiss")
                partial.replace(out)
            except BaseException:
                partial.unlink(missing_ok=True)
                raise
    finally:
        engine.dispose()
    return _info(out, manifest)


def _info(path: Path, manifest: dict) -> BackupInfo:
    return BackupInfo(path, manifest["revision"], manifest["store_id"], int(manifest["last_seq"]),
                      dict(manifest["rows"]), bool(manifest["has_index"]), float(manifest["created_at"]))


@contextmanager
def _archive(archive: str | Path) -> Iterator[tarfile.TarFile]:
    """The archive opened for reading; what is not a readable backup archive (no such file, a
    folder, not gzip'ed tar, a member missing) is a ValueError naming it."""
    try:
        tar = tarfile.open(archive, "r:gz")
    except (tarfile.TarError, OSError) as exc:
        raise ValueError(f"archive {archive}: not a readable backup archive ({exc})") from None
    with tar:
        try:
            yield tar
        except (tarfile.TarError, KeyError, EOFError, zlib.error, json.JSONDecodeError) as exc:
            raise ValueError(f"archive {archive}: not a readable backup archive ({exc!r})") from None


def read_manifest(archive: str | Path) -> BackupInfo:
    with _archive(archive) as tar:
        manifest = json.load(tar.extractfile("manifest.json"))
    if manifest.get("format") != FORMAT:
        raise ValueError(f"archive {archive}: format {manifest.get('format')!r}, expected {FORMAT!r}")
    return _info(Path(archive), manifest)


def restore(archive: str | Path, db_url: str, snapshot_path: str | Path | None = None) -> BackupInfo:
    """Restore ``archive`` into the empty store at ``db_url`` (created if needed), then migrate
    it to this code's schema head; the carried index snapshot goes to ``snapshot_path``. Raises
    ValueError when the store is not empty, the archive's schema revision is unknown here (a
    newer server wrote it) or a table file does not match its checksum."""
    from sgalign_server.store.db import current_revision, make_engine, migrate, schema_revisions

    info = read_manifest(archive)
    known = schema_revisions()
    if info.revision not in known:
        raise ValueError(f"archive schema revision {info.revision!r} is not one this server knows ({', '.join(known)}): "
                         "restore it with the server version that made it (or a newer one)")
    engine = make_engine(db_url, create=True)
    try:
        with engine.connect() as conn:
            revision = current_revision(conn)
            for table in _tables(conn):
                if table.name in ("fragments", "changes", "api_tokens") and conn.scalar(
                        select(func.count()).select_from(table)):
                    raise ValueError(f"db: the store at {engine.dialect.name} is not empty; restore needs an empty store")
        if revision and revision not in known:
            raise ValueError(f"db: the store's schema revision {revision!r} is not one this server knows ({', '.join(known)})")
        if revision != info.revision:  # an empty schema: brought to the archive's revision
            down = bool(revision) and known.index(revision) > known.index(info.revision)
            migrate(engine, info.revision, down=down)
        with _archive(archive) as tar, engine.connect() as conn:
            manifest = json.load(tar.extractfile("manifest.json"))
            tables = {t.name: t for t in _tables(conn)}
            conn.rollback()  # end the autobegun read; the restore is one transaction below
            missing = sorted(set(manifest["rows"]) - set(tables))
            if missing:
                raise ValueError(f"archive {archive}: tables {missing} are not in schema revision {info.revision!r}")
            with conn.begin():
                conn.execute(tables["store_meta"].delete())
                for table in tables.values():
                    if table.name not in manifest["rows"]:
                        continue
                    member = tar.extractfile(f"tables/{table.name}.jsonl")
                    digest, batch, n = hashlib.sha256(), [], 0
                    for line in io.TextIOWrapper(member, encoding="utf-8"):
                        digest.update(line.encode())
                        batch.append({k: _decode(v) for k, v in json.loads(line).items()})
                        if len(batch) >= _BATCH:
                            conn.execute(insert(table), batch)
                            n, batch = n + len(batch), []
                    if batch:
                        conn.execute(insert(table), batch)
                        n += len(batch)
                    if digest.hexdigest() != manifest["sha256"][table.name] or n != manifest["rows"][table.name]:
                        raise ValueError(f"archive {archive}: tables/{table.name}.jsonl does not match its checksum")
            if snapshot_path is not None:
                target = Path(snapshot_path)
                target.unlink(missing_ok=True)
                if info.has_index:
                    target.parent.mkdir(parents=True, exist_ok=True)
                    with tar.extractfile("index.faiss") as src, open(target.with_name(target.name + ".partial"), "wb") as dst:
                        shutil.copyfileobj(src, dst)
                    target.with_name(target.name + ".partial").replace(target)
        migrate(engine)  # the restored rows up to this code's schema, as a live store's would be
        with engine.begin() as conn:
            _advance_counters(conn, dict(manifest.get("id_high") or {}))
    finally:
        engine.dispose()
    return info
