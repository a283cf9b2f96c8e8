"""The `sgalign-server` command: serve, train, evaluate, bench and admin commands.

Each subcommand lives in its own module under ``sgalign_server.commands`` exposing
``register(subparsers)``; heavy imports (torch, FAISS, SQLAlchemy) happen inside the handler.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

COMMAND_MODULES: list[str] = [
    "sgalign_server.commands.serve",
    "sgalign_server.commands.reindex",
    "sgalign_server.commands.merge_state",
    "sgalign_server.commands.evaluate",
    "sgalign_server.commands.train",
    "sgalign_server.commands.calibrate",
    "sgalign_server.commands.fit_verdict",
    "sgalign_server.commands.bench",
    "sgalign_server.commands.token",
    "sgalign_server.commands.backup",
]


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="sgalign-server", description="The sgalign scene-graph map server.")
    ap.add_argument("--log-level", default="INFO", help="logging level (default %(default)s)")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from sgalign_server.process_tuning import keep_freed_memory

    keep_freed_memory()  # before the commands allocate: see process_tuning
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        print(f"sgalign-server {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
