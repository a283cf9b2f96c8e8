"""`sgalign graph --map M --format json --out FILE`: export a map's unified graph."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from sgalign_client.commands.connection import connect

FORMATS = ("json",)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("graph", help="export a map's unified graph", description=(
        "Export a map's unified graph. Until cross-fragment merging exists every stored node is its own "
        "cluster (the JSON says \"merged\": false)."))
    p.add_argument("--map", required=True, dest="map_id")
    p.add_argument("--format", choices=FORMATS, default="json", help="output format (default %(default)s)")
    p.add_argument("--out", type=Path, required=True, help="output file ('-' for stdout)")
    p.add_argument("--page-size", type=int, default=1000, help="nodes per streamed page (default %(default)s)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sgalign_client.commands.output import message_to_dict

    with connect(args) as client:
        graph = client.unified_graph(args.map_id, page_size=args.page_size)
    doc = {
        "map_id": graph.map_id, "merged": graph.merged,
        "nodes": [message_to_dict(n) for n in graph.nodes], "edges": [message_to_dict(e) for e in graph.edges],
    }
    text = json.dumps(doc, indent=1)
    if str(args.out) == "-":
        print(text)
    else:
        tmp = args.out.with_name(args.out.name + ".tmp")
        tmp.write_text(text + "\n")
        os.replace(tmp, args.out)
        print(f"wrote {len(graph.nodes)} nodes and {len(graph.edges)} edges of map {graph.map_id!r} to {args.out}")
    return 0
