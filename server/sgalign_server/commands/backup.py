"""`sgalign-server backup` / `restore`: a consistent archive of the store and index snapshot
(see sgalign_server/backup.py), taken while the server runs; restored into an empty store."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from sgalign_server.service.settings import Settings

    p = sub.add_parser("backup", help="write a consistent archive of the store and index snapshot",
                       description="Dump the store (one consistent read transaction; the server may keep "
                                   "serving) and the index snapshot into a portable .tar.gz archive.")
    Settings.add_arguments(p)
    p.add_argument("--out", required=True, help="the archive to write (e.g. sgalign-backup.tar.gz)")
    p.set_defaults(func=run_backup)
    r = sub.add_parser("restore", help="restore an archive into an empty store",
                       description="Load a backup archive into an empty store (SQLite in --data-dir, or --db); "
                                   "the archive's index snapshot is put where `serve` looks for it.")
    Settings.add_arguments(r)
    r.add_argument("archive", help="an archive written by `sgalign-server backup`")
    r.set_defaults(func=run_restore)


def _settings(args: argparse.Namespace):  # noqa: ANN202
    from sgalign_server.service.settings import Settings

    return Settings.from_args(args)


def run_backup(args: argparse.Namespace) -> int:
    from sgalign_server.backup import backup

    settings = _settings(args)
    info = backup(settings.db_url, args.out, settings.snapshot_path)
    total = sum(info.rows.values())
    print(f"backup {info.path}: {info.rows.get('fragments', 0)} fragment(s), {total} row(s), seq {info.last_seq}, "
          f"index snapshot {'included' if info.has_index else 'not included'}")
    return 0


def run_restore(args: argparse.Namespace) -> int:
    from sgalign_server.backup import read_manifest, restore

    settings = _settings(args)
    read_manifest(args.archive)  # a bad archive is refused before the data folder is made
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    info = restore(args.archive, settings.db_url, settings.snapshot_path)
    print(f"restored {args.archive}: {info.rows.get('fragments', 0)} fragment(s), seq {info.last_seq}, "
          f"index snapshot {'restored' if info.has_index else 'absent (rebuilt at start)'}")
    return 0
