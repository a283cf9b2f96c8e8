"""``sgalign convert``: a dataset file (plus its companions) -> a fragment file."""

from __future__ import annotations

import argparse

from sgalign_client.io.registry import FORMATS


def summary(fragment: object, out: str) -> str:
    """One line: where it went, node and edge counts, modalities (and which were derived)."""
    from sgalign_client.fragment import MODALITIES

    mods = ",".join(m for m in MODALITIES if m in fragment.modalities) or "none"  # type: ignore[attr-defined]
    derived = fragment.attributes.get("derived")  # type: ignore[attr-defined]
    return (f"wrote {out}: {len(fragment.nodes)} nodes, {len(fragment.edges)} edges, modalities {mods}"  # type: ignore[attr-defined]
            + (f" (derived: {derived})" if derived else ""))


def run(args: argparse.Namespace) -> int:
    from sgalign_client.io.fragment_file import write_fragment
    from sgalign_client.io.registry import load_inputs

    fragment = load_inputs(args.fmt, args.inputs, scan=args.scan, split=args.split,
                           map_id=args.map or "", session=args.session or "", key=args.key or "")
    write_fragment(fragment, args.out)
    print(summary(fragment, args.out))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "convert", help="turn dataset files into a fragment file",
        description="Read a scene graph in one of the supported formats and write it as a fragment file "
                    "(the proto3 JSON of sgalign.v1.Fragment). scannet-points takes the .npz plus an optional "
                    "layout .json, ScanRefer .json and Nr3D .csv; 3rscan takes the .npy plus an optional 3DSSG "
                    ".json and class-mapping .csv; the other formats take one file.")
    p.add_argument("--from", dest="fmt", required=True, choices=FORMATS, metavar="FORMAT",
                   help=f"input format: {', '.join(FORMATS)}")
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="input file(s)")
    p.add_argument("--out", required=True, metavar="FRAGMENT_FILE", help="fragment file to write")
    p.add_argument("--map", help="map id to set on the fragment")
    p.add_argument("--session", help="session (robot run) to set on the fragment")
    p.add_argument("--key", help="client-chosen fragment key to set")
    p.add_argument("--scan", help="3dssg: the scan to take (default: the first); points: the scan id")
    p.add_argument("--split", help="3dssg/3rscan: one split of the scan's graph (default: all, merged)")
    p.set_defaults(func=run)
