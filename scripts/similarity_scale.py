"""The similarity scale of a model on layouts pairs: where true node pairs and all other node pairs
sit, and how many other pairs pass the verification's similarity floor per true pair.

The registration of issue 5 takes its candidates from node similarities (``VerifyConfig``:
``min_similarity``, the dual-softmax ``temperature``, ``top_k``), chosen with the shipped model;
a model whose non-matching pairs sit higher hands it more look-alikes. Compare two models with

    SGALIGN_DATA=../shared/data PYTHONHASHSEED=0 .venv/bin/python scripts/similarity_scale.py shipped W.pt
"""

from __future__ import annotations

import argparse

import numpy as np

from sgalign_server.evaluate import EvalOptions, load_matcher, load_pair_set
from sgalign_server.matching.verify import VerifyConfig


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+", help="'shipped', 'baseline' or a weights path")
    ap.add_argument("--split", default="validation")
    ap.add_argument("--pairs", type=int, default=60)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    floor = VerifyConfig().min_similarity
    pair_set = load_pair_set(EvalOptions(dataset="scannet-layouts", split=args.split, n_pairs=args.pairs, seed=args.seed))
    for name in args.models:
        encoder = load_matcher(name)
        true_sims, other_sims, passing = [], [], []
        for pair in pair_set.pairs:
            if not pair.overlap:
                continue
            S = encoder.encode(pair.source) @ encoder.encode(pair.reference).T
            src = {n.id: i for i, n in enumerate(pair.source.nodes)}
            ref = {n.id: i for i, n in enumerate(pair.reference.nodes)}
            true = np.zeros(S.shape, dtype=bool)
            for a, b in pair.correspondences:
                true[src[a], ref[b]] = True
            true_sims.append(S[true])
            other_sims.append(S[~true])
            passing.append(((S >= floor) & ~true).sum() / max(int(true.sum()), 1))
        t, o = np.concatenate(true_sims), np.concatenate(other_sims)
        print(f"{name}: true pairs cosine median {np.median(t):.3f} (10th percentile {np.percentile(t, 10):.3f}); "
              f"other pairs median {np.median(o):.3f}, 99th percentile {np.percentile(o, 99):.3f}; "
              f"other pairs >= {floor} per true pair {np.mean(passing):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
