"""`sgalign-server token create|list|revoke`: API tokens in the store (secrets shown once).

    sgalign-server token create --map lab --role writer [--label robot1] [--json]
    sgalign-server token list [--map lab] [--json]
    sgalign-server token revoke 0123456789ab

They act on the same store as `serve` (``--data-dir`` / ``--db`` or their environment
variables); a running server picks a change up within its token cache time (2 s).
"""

from __future__ import annotations

import argparse
import datetime
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("token", help="create, list and revoke API tokens",
                       description="API tokens: each grants one role (reader < writer < admin) on one map ('*' = all).")
    tsub = p.add_subparsers(dest="token_command", required=True, metavar="ACTION")

    def store_flags(q: argparse.ArgumentParser) -> None:
        q.add_argument("--data-dir", default=None, help="data folder (env SGALIGN_DATA_DIR; default ./sgalign-data)")
        q.add_argument("--db", default=None, help="database URL (env SGALIGN_DB; default SQLite in the data folder)")
        q.add_argument("--json", action="store_true", help="machine-readable output")

    c = tsub.add_parser("create", help="create a token and print its secret (shown only this once)")
    c.add_argument("--map", required=True, dest="map_id", help="the map it grants ('*' = every map)")
    c.add_argument("--role", required=True, choices=["reader", "writer", "admin"])
    c.add_argument("--label", default="", help="a note for operators (who holds it)")
    store_flags(c)
    c.set_defaults(func=run_create)
    ls = tsub.add_parser("list", help="list tokens (never their secrets)")
    ls.add_argument("--map", default=None, dest="map_id", help="only tokens of this map")
    store_flags(ls)
    ls.set_defaults(func=run_list)
    r = tsub.add_parser("revoke", help="revoke a token by its id")
    r.add_argument("token_id", help="the 12-hex-digit id (the part after sgat_)")
    store_flags(r)
    r.set_defaults(func=run_revoke)


def _repository(args: argparse.Namespace):  # noqa: ANN202
    from sgalign_server.service.settings import Settings
    from sgalign_server.store.db import make_engine, migrate
    from sgalign_server.store.tokens import TokenRepository

    settings = Settings.from_args(argparse.Namespace(data_dir=args.data_dir, db=args.db))
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    engine = make_engine(settings.db_url)
    migrate(engine)
    return TokenRepository(engine), engine


def _row(info) -> dict:  # noqa: ANN001 - a TokenInfo
    def when(t: float | None) -> str | None:
        return None if t is None else datetime.datetime.fromtimestamp(t, datetime.timezone.utc).isoformat(timespec="seconds")

    return {"id": info.token_id, "map": info.map_id, "role": info.role.name, "label": info.label,
            "created": when(info.created_at), "revoked": when(info.revoked_at)}


def run_create(args: argparse.Namespace) -> int:
    repo, engine = _repository(args)
    try:
        new = repo.create(args.map_id, args.role, args.label)
    finally:
        engine.dispose()
    if args.json:
        print(json.dumps({**_row(new.info), "token": new.text}))
    else:
        print(new.text)
        print(f"# token {new.info.token_id}: {new.info.role.name} of map {new.info.map_id!r}. The secret is shown "
              "only now; the server keeps its hash.", flush=True)
    return 0


def run_list(args: argparse.Namespace) -> int:
    repo, engine = _repository(args)
    try:
        rows = [_row(i) for i in repo.list(args.map_id)]
    finally:
        engine.dispose()
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"{'ID':<14}{'MAP':<20}{'ROLE':<8}{'CREATED':<27}{'REVOKED':<27}LABEL")
    for r in rows:
        print(f"{r['id']:<14}{r['map'][:19]:<20}{r['role']:<8}{r['created']:<27}{(r['revoked'] or '-'):<27}{r['label']}")
    return 0


def run_revoke(args: argparse.Namespace) -> int:
    from sgalign_server.store.errors import NotFound

    repo, engine = _repository(args)
    try:
        info = repo.revoke(args.token_id)
    except NotFound as e:
        raise ValueError(str(e)) from None
    finally:
        engine.dispose()
    print(json.dumps(_row(info)) if args.json else f"revoked token {info.token_id} ({info.role.name} of {info.map_id!r})")
    return 0
