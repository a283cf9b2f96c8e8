"""`sgalign upload FILE... --map M --session S [--key K]`: store fragment files on the server."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sgalign_client.commands.connection import add_json_flag, connect


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("upload", help="upload fragment files", description=(
        "Upload fragment files (see `sgalign convert`). With --key the upload is idempotent: repeating it "
        "returns the stored fragment; with several files --key is a prefix and each file's key is KEY/<file name>. "
        "Every file is read and checked before the first upload; when an upload fails, the files stored "
        "before it are still listed."))
    p.add_argument("files", nargs="+", type=Path, metavar="FILE")
    p.add_argument("--map", required=True, dest="map_id", help="the map to add to")
    p.add_argument("--session", required=True, help="the robot's session")
    p.add_argument("--key", default=None, help="idempotency key (default: the fragment file's own key)")
    add_json_flag(p)
    p.set_defaults(func=run)


def _progress(total: int):  # noqa: ANN202
    """A progress bar on stderr for bulk uploads (tqdm when installed)."""
    if total < 2:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, unit="fragment", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    from sgalign_client.io.fragment_file import SEND_LIMITS, read_fragment

    fragments = [read_fragment(path, SEND_LIMITS) for path in args.files]  # every file checked before any upload
    replies = []
    bar = _progress(len(args.files))
    try:
        with connect(args) as client:
            for path, fragment in zip(args.files, fragments):
                key = args.key
                if key is not None and len(args.files) > 1:
                    key = f"{key}/{path.name}"
                replies.append((path, client.upload(fragment, key=key, map_id=args.map_id, session=args.session)))
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        if replies:  # after a failed upload too: what was stored before it (main then prints the error)
            _print_replies(args, replies)
    return 0


def _print_replies(args: argparse.Namespace, replies: list) -> None:
    from sgalign_client.commands.output import print_json, print_table

    if args.json:
        print_json([r for _, r in replies])
        return
    print_table(["file", "fragment", "nodes", "created", "best overlap", "score", "overlaps"], [
        (path.name, r.fragment.fragment_id, len(r.node_ids), r.created,
         r.overlaps[0].fragment_id if r.overlaps else None,
         r.overlaps[0].alignment_score if r.overlaps else None,
         r.overlaps[0].overlaps if r.overlaps else None)
        for path, r in replies
    ])
