"""The `sgalign` command: the robot-side client CLI.

Each subcommand lives in its own module under ``sgalign_client.commands`` exposing
``register(subparsers)``; the module imports its heavy dependencies inside its handler so
``sgalign --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

#: (subcommand module) in help order. A module's register() adds one or more subcommands.
COMMAND_MODULES = [
    "sgalign_client.commands.convert",
    "sgalign_client.commands.upload",
    "sgalign_client.commands.match",
    "sgalign_client.commands.overlap",
    "sgalign_client.commands.align",
    "sgalign_client.commands.graph",
    "sgalign_client.commands.fragments",
    "sgalign_client.commands.delete",
]


def build_parser() -> argparse.ArgumentParser:
    from sgalign_client.commands.connection import message_bytes, positive_seconds

    ap = argparse.ArgumentParser(prog="sgalign", description="Client of the sgalign scene-graph map server.")
    ap.add_argument("--server", default=os.environ.get("SGALIGN_SERVER", "localhost:50051"),
                    help="host:port of the map server (env SGALIGN_SERVER; default %(default)s)")
    ap.add_argument("--token", default=os.environ.get("SGALIGN_TOKEN"), help="API token (env SGALIGN_TOKEN)")
    ap.add_argument("--tls-ca", default=os.environ.get("SGALIGN_TLS_CA"),
                    help="connect over TLS, trusting this PEM CA (env SGALIGN_TLS_CA)")
    ap.add_argument("--tls-cert", default=os.environ.get("SGALIGN_TLS_CLIENT_CERT"),
                    help="client certificate (PEM) for mutual TLS (env SGALIGN_TLS_CLIENT_CERT)")
    ap.add_argument("--tls-key", default=os.environ.get("SGALIGN_TLS_CLIENT_KEY"),
                    help="client private key (PEM) for mutual TLS (env SGALIGN_TLS_CLIENT_KEY)")
    ap.add_argument("--timeout", type=positive_seconds, default=30.0,
                    help="deadline per call in seconds (default %(default)s)")
    ap.add_argument("--max-message-bytes", type=message_bytes,
                    default=os.environ.get("SGALIGN_MAX_MESSAGE_BYTES") or None,
                    help="the server's unary message limit (its --max-message-bytes; env SGALIGN_MAX_MESSAGE_BYTES; "
                    "default 4 MiB): bigger fragments are uploaded by UploadFragmentStream")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # the reader went away (`sgalign match ... | head`): stop quietly, as cat does
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # no second error when Python flushes stdout at exit
        return 141  # 128 + SIGPIPE, the shell's status for a writer killed by a closed pipe
    except Exception as e:  # the user gets one readable line, not a traceback
        from sgalign_client.errors import describe

        print(f"sgalign {args.command}: error: {describe(e)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
