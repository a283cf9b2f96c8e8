"""`sgalign-server merge-state`: how much of each map's merge state a start would replay, and a
rebuild of what it would not (sgalign_server/merge_records.py)."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    from sgalign_server.service.settings import Settings

    p = sub.add_parser("merge-state", help="merge records per map: replayable at start, or to merge again",
                       description="Per map: its fragments, those whose merge record is valid for the current model "
                                   "and merge settings (a start replays them, verifying nothing) and those a start "
                                   "would merge again (no record, or one written under another model or verdict). "
                                   "With --rebuild, merge those now and record them, so that the next `serve` starts "
                                   "with every map replayable (e.g. after `reindex` or `fit-verdict`). Run it while "
                                   "no server writes to the store.")
    Settings.add_arguments(p)
    p.add_argument("--rebuild", action="store_true", help="merge and record the fragments without a valid record")
    p.add_argument("--json", action="store_true", help="print the counts as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from sgalign_server.map_merge import MapMerger
    from sgalign_server.merge_records import RecordBook, fingerprint
    from sgalign_server.service.app import load_model, merge_config_of
    from sgalign_server.service.settings import Settings
    from sgalign_server.store.repository import Store

    settings = Settings.from_args(args)
    encoder = load_model(settings.model)
    config = merge_config_of(encoder)
    store = Store.open(settings.db_url, create=False)
    try:
        book = RecordBook(store, fingerprint(config, encoder.version))

        def counts() -> list[dict]:
            rows = []
            for m in store.list_maps():
                valid = len(book.load(m.map_id))
                rows.append({"map_id": m.map_id, "fragments": m.num_fragments, "replayable": valid,
                             "to_merge": m.num_fragments - valid})
            return rows

        rows = counts()
        if args.rebuild and any(r["to_merge"] for r in rows):
            todo = [r for r in rows if r["to_merge"]]
            merger = MapMerger(lambda fid: store.fragment_with_embeddings(fid, encoder.version),
                               lambda map_id: store.list_fragments(map_id=map_id), config, records=book)
            with tqdm(total=sum(r["fragments"] for r in todo), unit="fragment", desc="merge state") as bar:
                for r in todo:  # one map at a time: replayed where recorded, the rest merged and recorded
                    merger.warm([r["map_id"]])
                    bar.update(r["fragments"])
            rows = counts()
    finally:
        store.close()
    if args.json:
        print(json.dumps({"model_version": encoder.version, "fingerprint": book.fingerprint, "maps": rows}, indent=1))
    else:
        print(f"merge records for model {encoder.version} (fingerprint {book.fingerprint}):")
        for r in rows:
            print(f"  {r['map_id']}: {r['fragments']} fragment(s), {r['replayable']} replayable, {r['to_merge']} to merge")
        if not rows:
            print("  (no maps)")
    return 0
