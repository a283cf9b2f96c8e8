"""`sgalign match FILE|--fragment ID --map M --top-k 5`: the stored nodes most similar to each query node."""

from __future__ import annotations

import argparse
from pathlib import Path

from sgalign_client.commands.connection import add_json_flag, connect, positive_int


def add_query_arguments(p: argparse.ArgumentParser) -> None:
    """FILE or --fragment ID, and the scope flags (shared with `overlap`)."""
    p.add_argument("file", nargs="?", type=Path, metavar="FILE", help="a fragment file (encoded, not stored)")
    p.add_argument("--fragment", default=None, help="a stored fragment's id instead of FILE")
    p.add_argument("--map", default="", dest="map_id", help="search this map (default: every map you may read)")
    p.add_argument("--session", action="append", default=[], dest="sessions",
                   help="only this session of --map (repeatable)")
    p.add_argument("--in-fragment", action="append", default=[], dest="fragment_ids",
                   help="only this stored fragment (repeatable)")


def query_of(args: argparse.Namespace):  # noqa: ANN201 - Fragment | str
    if (args.file is None) == (args.fragment is None):
        raise ValueError("give either FILE or --fragment ID")
    if args.fragment is not None:
        return args.fragment
    from sgalign_client.io.fragment_file import SEND_LIMITS, read_fragment

    return read_fragment(args.file, SEND_LIMITS)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("match", help="match the nodes of a fragment against stored nodes")
    add_query_arguments(p)
    p.add_argument("--top-k", type=positive_int, default=5, help="matches per query node (default %(default)s)")
    p.add_argument("--min-similarity", type=float, default=None, help="drop matches below this cosine similarity")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sgalign_client.commands.output import print_json, print_table

    with connect(args) as client:
        reply = client.match(query_of(args), map_id=args.map_id, sessions=args.sessions,
                             fragment_ids=args.fragment_ids, top_k=args.top_k, min_similarity=args.min_similarity)
    if args.json:
        print_json(reply)
        return 0
    print_table(["query node", "rank", "similarity", "stored node", "node id", "fragment", "session"], [
        (row.node_key, m.rank, m.similarity, m.node_key, m.node_id, m.fragment_id, m.session)
        for row in reply.nodes for m in row.matches
    ])
    return 0
