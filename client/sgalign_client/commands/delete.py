"""`sgalign delete --fragment ID | --session S --map M`: remove stored fragments."""

from __future__ import annotations

import argparse

from sgalign_client.commands.connection import add_json_flag, connect


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("delete", help="delete a stored fragment or a whole session")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--fragment", help="the fragment id to delete")
    which.add_argument("--session", help="delete every fragment of this session (needs --map)")
    p.add_argument("--map", default="", dest="map_id")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sgalign_client.commands.output import print_json

    if args.session is not None and not args.map_id:
        raise ValueError("--session needs --map")
    with connect(args) as client:
        if args.fragment is not None:
            deleted = [client.delete_fragment(args.fragment).fragment_id]
        else:
            deleted = client.delete_session(args.map_id, args.session)
    if args.json:
        print_json({"deleted": deleted})
    else:
        print(f"deleted {len(deleted)} fragment(s): {', '.join(deleted)}")
    return 0
