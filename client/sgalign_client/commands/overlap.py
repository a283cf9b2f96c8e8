"""`sgalign overlap FILE --map M`: which stored fragments overlap this one, and where it sits."""

from __future__ import annotations

import argparse

from sgalign_client.commands.connection import add_json_flag, connect, positive_int
from sgalign_client.commands.match import add_query_arguments, query_of


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("overlap", help="score a fragment against the stored fragments")
    add_query_arguments(p)
    p.add_argument("--max-results", type=positive_int, default=10, help="stored fragments listed (default %(default)s)")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sgalign_client.commands.output import print_json, print_table, transform_cell

    with connect(args) as client:
        reply = client.overlap(query_of(args), map_id=args.map_id, sessions=args.sessions,
                               fragment_ids=args.fragment_ids, max_results=args.max_results)
    if args.json:
        print_json(reply)
        return 0
    print(f"overlap threshold {reply.overlap_threshold:.3f}")
    print_table(["fragment", "map", "session", "score", "mutual matches", "overlaps", "inliers", "rmse", "transform"], [
        (r.fragment_id, r.map_id, r.session, r.alignment_score, r.mutual_matches, r.overlaps,
         r.registration.inliers if r.HasField("registration") else None,
         r.registration.rmse if r.HasField("registration") else None,
         transform_cell(r.registration.transform.matrix) if r.HasField("registration") else None)
        for r in reply.results
    ])
    return 0
