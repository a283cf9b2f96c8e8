"""`sgalign-server reindex`: re-encode stored fragments with the current model version."""

from __future__ import annotations

import argparse
import logging

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    from sgalign_server.service.settings import Settings

    p = sub.add_parser("reindex", help="re-encode stored nodes with the current model",
                       description="Re-encode every stored fragment whose embeddings of the current model version "
                                   "are missing (all of them with --force), then drop the index snapshot so the next "
                                   "`serve` rebuilds it from the store.")
    Settings.add_arguments(p)
    p.add_argument("--force", action="store_true", help="re-encode even fragments that have current embeddings")
    p.add_argument("--batch", type=int, default=16, help="fragments encoded per batch (default %(default)s)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from sgalign_server.service.app import load_model
    from sgalign_server.service.settings import Settings
    from sgalign_server.store.errors import NotFound
    from sgalign_server.store.repository import Store

    settings = Settings.from_args(args)
    encoder = load_model(settings.model)
    store = Store.open(settings.db_url, create=False)
    try:
        todo = []
        for stored in store.list_fragments():
            if not args.force:
                try:
                    store.fragment_embeddings(stored.fragment_id, encoder.version)
                    continue
                except NotFound:
                    pass
            todo.append(stored.fragment_id)
        done = 0
        with tqdm(total=len(todo), unit="fragment", desc=f"reindex -> {encoder.version}") as bar:
            for start in range(0, len(todo), max(1, args.batch)):
                ids = todo[start:start + max(1, args.batch)]
                fragments = [store.get_fragment(fid)[1] for fid in ids]
                for fid, vectors in zip(ids, encoder.encode_many(fragments)):
                    store.replace_embeddings(fid, vectors, encoder.version)
                    done += 1
                    bar.update(1)
    finally:
        store.close()
    if settings.snapshot_path.exists():
        settings.snapshot_path.unlink()
        log.info("removed the index snapshot %s; `serve` rebuilds it", settings.snapshot_path)
    print(f"re-encoded {done} fragment(s) with {encoder.name} {encoder.version}")
    return 0
