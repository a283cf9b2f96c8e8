"""Decoding a fragment the server already holds: from the store (``Store.get_fragment``: what the
merge state's build and every cache miss pay) and from its protobuf bytes (``maps.deserialized``:
what the encoder and merge children pay per upload), on the upload benchmark's 30-node P+S+T+R
fragments. Medians over rounds of the per-fragment mean.

    .venv/bin/python benchmarks/bench_decode.py [--fragments 50] [--rounds 7]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_upload import make_fragments  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fragments", type=int, default=50)
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args()

    from sgalign_server.maps import deserialized, serialized
    from sgalign_server.matching.baseline import BaselineEncoder
    from sgalign_server.store import Store

    frags = make_fragments(args.fragments)
    encoder = BaselineEncoder()
    with tempfile.TemporaryDirectory(prefix="sgalign-decode-") as tmp:
        store = Store.open(Store.sqlite_url(tmp))
        try:
            ids = [store.add_fragment(f, encoder.encode(f), encoder.version, f"h{i}").fragment_id
                   for i, f in enumerate(frags)]
            data = [serialized(f) for f in frags]

            def per_fragment(fn, items) -> float:  # noqa: ANN001
                rounds = []
                for _ in range(args.rounds):
                    t = time.perf_counter()
                    for x in items:
                        fn(x)
                    rounds.append((time.perf_counter() - t) / len(items))
                return 1000 * statistics.median(rounds)

            stored_ms = per_fragment(store.get_fragment, ids)
            proto_ms = per_fragment(deserialized, data)
        finally:
            store.close()
    print(f"{args.fragments} fragments of 30 nodes: from the store {stored_ms:.2f} ms, "
          f"from protobuf bytes {proto_ms:.2f} ms per fragment (medians of {args.rounds} rounds)")


if __name__ == "__main__":
    main()
