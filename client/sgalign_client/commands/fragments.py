"""`sgalign fragments [--map M] [--session S]`: list stored fragments (or `--maps`: the maps)."""

from __future__ import annotations

import argparse
import time

from sgalign_client.commands.connection import add_json_flag, connect


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fragments", help="list stored fragments")
    p.add_argument("--map", default="", dest="map_id", help="only this map")
    p.add_argument("--session", default="", help="only this session (needs --map)")
    p.add_argument("--maps", action="store_true", help="list the maps instead")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sgalign_client.commands.output import print_json, print_table

    with connect(args) as client:
        if args.maps:
            maps = client.list_maps()
            if args.json:
                print_json(maps)
            else:
                print_table(["map", "sessions", "fragments", "nodes"],
                            [(m.map_id, m.num_sessions, m.num_fragments, m.num_nodes) for m in maps])
            return 0
        fragments = client.list_fragments(args.map_id, args.session)
    if args.json:
        print_json(fragments)
        return 0
    print_table(["fragment", "map", "session", "key", "nodes", "edges", "created", "model"], [
        (f.fragment_id, f.map_id, f.session, f.key or None, f.num_nodes, f.num_edges,
         time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(f.created_at)), f.model_version)
        for f in fragments
    ])
    return 0
