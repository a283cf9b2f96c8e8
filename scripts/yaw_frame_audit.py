"""How often the P encoder's canonical frame (PCA yaw, sign by the third moment) disagrees between
the two sides of a true node pair, and how well those pairs match.

For every anchor of the synthetic P-only evaluation pairs (``evaluate --dataset synthetic
--modalities P``, same pairs for the same ``--pairs`` and ``--seed``), the canonical yaw of the
source object's sampled points plus the pair's true yaw is compared with the reference object's;
the anchors are grouped by that disagreement (0-5, 5-45, 45-135, 135-180 degrees: a consistent
frame, a drifting axis, the other horizontal axis taken as principal, the other sign) and each
group's MRR and Hits@1 (SGAligner convention, joint embeddings of ``--model``) are printed.

    SGALIGN_DATA=../shared/data .venv/bin/python scripts/yaw_frame_audit.py --seed 1 [--model shipped|W.pt]
"""

from __future__ import annotations

import argparse

import numpy as np

from sgalign_server.evaluate import EvalOptions, load_matcher, load_pair_set
from sgalign_server.matching import metrics
from sgalign_server.model.point_encoder import canonical_axes, farthest_point_sample

GROUPS = ((0.0, 5.0), (5.0, 45.0), (45.0, 135.0), (135.0, 180.1))


def canonical_yaw(points: np.ndarray, k: int = 512) -> float:
    """The yaw (radians) of the axis the encoder's canonicalisation (:func:`canonical_axes`) turns
    onto +x for ``points`` after sampling them to ``k`` as the encoder does."""
    if len(points) > k:
        points = points[farthest_point_sample(points, k)]
    p = points.astype(np.float64)
    axis = canonical_axes((p - p.mean(axis=0))[None])[0]
    return float(np.arctan2(axis[1], axis[0]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=40)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--model", default="shipped")
    args = ap.parse_args(argv)
    pair_set = load_pair_set(EvalOptions(dataset="synthetic", n_pairs=args.pairs, seed=args.seed, modalities="P"))
    encoder = load_matcher(args.model)
    rows = []  # (|disagreement| degrees, rank)
    for pair in pair_set.pairs:
        if not pair.overlap:
            continue
        T = pair.T_ref_from_src
        true_yaw = float(np.arctan2(T[1, 0], T[0, 0]))
        src = {n.id: i for i, n in enumerate(pair.source.nodes)}
        ref = {n.id: i for i, n in enumerate(pair.reference.nodes)}
        anchors = np.array([[src[a], ref[b]] for a, b in pair.correspondences])
        ranks = metrics.sgaligner_ranks(encoder.encode(pair.source), encoder.encode(pair.reference), anchors)
        for (i, j), rank in zip(anchors, ranks):
            p, q = pair.source.nodes[i].points, pair.reference.nodes[j].points
            if p is None or q is None:
                continue
            d = canonical_yaw(q) - canonical_yaw(p) - true_yaw
            rows.append((abs(np.degrees((d + np.pi) % (2 * np.pi) - np.pi)), float(rank)))
    r = np.array(rows)
    print(f"{len(r)} anchors, model {args.model}: MRR {np.mean(1 / r[:, 1]):.4f}")
    for lo, hi in GROUPS:
        m = (r[:, 0] >= lo) & (r[:, 0] < hi)
        if m.any():
            print(f"  frames disagree by {lo:>5.0f}-{min(hi, 180):>3.0f} deg: {m.sum():4d} anchors ({100 * m.mean():4.1f} %), "
                  f"MRR {np.mean(1 / r[m, 1]):.3f}, Hits@1 {np.mean(r[m, 1] == 1):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
