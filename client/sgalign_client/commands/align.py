"""`sgalign align A B`: node correspondences, alignment score and transform of two stored fragments."""

from __future__ import annotations

import argparse

from sgalign_client.commands.connection import add_json_flag, connect


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("align", help="align two stored fragments (source A onto reference B)")
    p.add_argument("source", metavar="A", help="stored fragment id (source)")
    p.add_argument("reference", metavar="B", help="stored fragment id (reference)")
    p.add_argument("--min-similarity", type=float, default=None, help="drop matches below this similarity")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sgalign_client.commands.output import print_json, print_table, transform_cell

    with connect(args) as client:
        reply = client.align(args.source, args.reference, min_similarity=args.min_similarity)
    if args.json:
        print_json(reply)
        return 0
    reg = reply.registration if reply.HasField("registration") else None
    print(f"alignment score {reply.alignment_score:.3f} (threshold {reply.overlap_threshold:.3f}): "
          f"{'overlap' if reply.overlaps else 'no overlap'}")
    if reg is not None:
        print(f"transform {transform_cell(reg.transform.matrix)}; {reg.inliers} inliers, rmse {reg.rmse:.3f} m, "
              f"confidence {reg.confidence:.2f}")
    else:
        print("registration failed (too few consistent matches)")
    print_table(["source node", "reference node", "similarity"], [
        (m.source_node_key, m.reference_node_key, m.similarity) for m in reply.matches
    ])
    return 0
