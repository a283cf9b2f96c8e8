"""The client commands' connection: the global --server/--token/--timeout flags -> a MapClient."""

from __future__ import annotations

import argparse

from sgalign_client.client import MapClient


def connect(args: argparse.Namespace) -> MapClient:
    return MapClient(args.server, token=args.token, timeout=args.timeout)


def add_json_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print JSON for scripts instead of a table")
