"""The client commands' connection: the global --server/--token/--timeout/... flags -> a MapClient."""

from __future__ import annotations

import argparse
import math

from sgalign_client.client import DEFAULT_MAX_MESSAGE_BYTES, ClientTls, MapClient


def connect(args: argparse.Namespace) -> MapClient:
    ca, cert, key = (getattr(args, n, None) or "" for n in ("tls_ca", "tls_cert", "tls_key"))
    tls = ClientTls(ca=ca, cert=cert, key=key) if (ca or cert or key) else None
    limit = getattr(args, "max_message_bytes", None) or DEFAULT_MAX_MESSAGE_BYTES
    return MapClient(args.server, token=args.token, timeout=args.timeout, tls=tls, max_message_bytes=limit)


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (a count of results or nodes per page)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def message_bytes(text: str) -> int:
    """argparse type: a message size limit in bytes, >= 1024 (room for a stream chunk's header)."""
    value = positive_int(text)
    if value < 1024:
        raise argparse.ArgumentTypeError(f"must be >= 1024, got {value}")
    return value


def positive_seconds(text: str) -> float:
    """argparse type: a finite number of seconds > 0 (a deadline)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def add_json_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print JSON for scripts instead of a table")
