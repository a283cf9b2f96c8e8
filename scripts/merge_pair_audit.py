"""Audit of the registrations behind the merge: every fragment pair of the merge scenarios, verified.

``sgalign-server evaluate --task merge`` reports what the map makes of the scenarios; this says
why, pair by pair. For the same scenarios (same dataset, split, count and seed) it verifies every
pair of fragments of one scan with the merge's verification (``MergeConfig().verify`` with the
model's learned verdict when it has one, the checks computed as the merge does) and counts:

* by what the pair shares (fewer than 3 objects; 3 or more, one of them uncut in both fragments;
  ... uncut in one fragment only; ... all cut in both): how many got the right transform (RMSE of
  the shared objects' box centres under the estimate against the truth < 0.2 m, the registration
  success of ``evaluate``), a wrong one, or none, and how many of each the merge verdict accepts
  (and, of the wrong ones accepted, how many still draw right node links: ``fit_verdict.links_right``);
* for the wrong transforms of pairs that share 3 or more objects: whether the registration's own
  hypothesis score ranks the true transform above the estimate (then the search missed it) or
  below (then the score prefers the wrong one);
* pairs of fragments of different places (one fragment of each scenario against fragments of
  three other scenarios): how many the verdict accepts;
* with ``--alternatives H``, for the pairs sharing 2 or more objects: at which rank the right
  transform sits among the H best distinct hypotheses of the registration's own search (each
  refitted as the registration refits its winner; distinct: 3 degrees or 0.3 m apart), and what
  the learned verdict would link if it judged all H and took the likeliest (against what it
  links judging the registration's one answer).

    .venv/bin/python scripts/merge_pair_audit.py [--dataset scannet-layouts] [--split validation]
        [--scenarios 50] [--seed 0] [--model shipped] [--merge-verdict model|evidence] [--alternatives H]
        [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from dataclasses import replace
from itertools import combinations

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="scannet-layouts", choices=("scannet-layouts", "synthetic", "scannet-points"))
    ap.add_argument("--split", default="validation")
    ap.add_argument("--scenarios", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--model", default="shipped")
    ap.add_argument("--merge-verdict", default="model", choices=("model", "evidence"),
                    help="the model's learned merge verdict (when it has one) or the evidence rules")
    ap.add_argument("--alternatives", type=int, default=0,
                    help="also rank the right transform among this many distinct hypotheses (learned verdict)")
    ap.add_argument("--json", default="")
    args = ap.parse_args(argv)

    from sgalign_client.geometry import invert
    from sgalign_client.modalities import parse_modalities
    from sgalign_server import evaluate as E
    from sgalign_server.data.protocol import set_seed
    from sgalign_server.encoding import merge_verdict
    from sgalign_server.evaluate_merge import _scans, make_scenarios, place_of, scan_box_sizes, uncut_in
    from sgalign_server.fit_verdict import links_right
    from sgalign_server.matching.box_registration import _MatchTerms, _score, node_geometry
    from sgalign_server.matching.global_map import MergeConfig
    from sgalign_server.matching.metrics import registration_error
    from sgalign_server.matching.similarity import cosine_similarity
    from sgalign_server.matching.verify import dual_softmax, verify_pair
    from sgalign_server.process_tuning import keep_freed_memory

    keep_freed_memory()
    set_seed(args.seed)
    opts = E.EvalOptions(dataset=args.dataset, split=args.split, n_pairs=args.scenarios, seed=args.seed)
    scans = _scans(args.dataset, opts)
    scenarios = make_scenarios(scans, args.scenarios, args.seed, parse_modalities(E.DEFAULT_MODALITIES[args.dataset]),
                               args.dataset)
    encoder = E.load_matcher(args.model)
    base = MergeConfig().verify
    verdict = merge_verdict(encoder) if args.merge_verdict == "model" else None
    merge_cfg = replace(base, verdict=verdict, registration=replace(base.registration, seed=args.seed))
    thr = merge_cfg.registration.inlier_threshold
    vectors = {(i, k): np.asarray(encoder.encode(f), dtype=np.float32)
               for i, sc in enumerate(scenarios) for k, f in enumerate(sc.fragments)}

    def verify(i: int, a: int, j: int, b: int):  # noqa: ANN202
        fa, fb = scenarios[i].fragments[a], scenarios[j].fragments[b]
        ga, gb = node_geometry(fa), node_geometry(fb)
        va, vb = vectors[(i, a)], vectors[(j, b)]
        sim = cosine_similarity(va, vb)
        v = verify_pair(fa, fb, sim, merge_cfg, src_embeddings=va, ref_embeddings=vb, src_geometry=ga, ref_geometry=gb)
        return v, ga, gb, sim

    table: Counter = Counter()
    failures: Counter = Counter()
    for i, sc in enumerate(scenarios):
        full = scan_box_sizes(scans[i % len(scans)])
        for a, b in combinations(range(len(sc.fragments)), 2):
            fa, fb = sc.fragments[a], sc.fragments[b]
            A, B = {n.id: n for n in fa.nodes}, {n.id: n for n in fb.nodes}
            shared = set(A) & set(B)
            if not shared:
                continue
            kept = uncut_in(full, A, B, shared)
            if len(shared) < 3:
                kind = "shares 1-2 objects"
            elif any(x and y for x, y in kept):
                kind = ">= 3, one uncut in both"
            elif any(x or y for x, y in kept):
                kind = ">= 3, one uncut in one"
            else:
                kind = ">= 3, all cut in both"
            v, ga, gb, sim = verify(i, a, i, b)
            if v.registration is None:
                table[(kind, "none", v.overlaps)] += 1
                continue
            T, Tt = np.asarray(v.registration.T), invert(sc.T_scan_from_fragment[b]) @ sc.T_scan_from_fragment[a]
            rows = [k for k, n in enumerate(fa.nodes) if n.id in shared and ga.placed[k]]
            err = registration_error(T, Tt, ga.centres[rows])
            right = err.success
            table[(kind, "right" if right else "wrong", v.overlaps)] += 1
            if not right and v.overlaps and links_right(T, err.rmse, fa, fb, ga, gb, sim, v.verified):
                table[(kind, "wrong, links right", True)] += 1
            if not right and len(shared) >= 3:
                cands = v.candidates
                mt = np.array([[m.source, m.reference] for m in cands], dtype=np.int64)
                w = np.maximum(dual_softmax(sim, merge_cfg.temperature)[mt[:, 0], mt[:, 1]], 1e-3)
                terms = _MatchTerms(ga, gb, mt)

                def score(X: np.ndarray) -> float:
                    res, _, cert = terms.residuals(X[None, :3, :3], X[None, :3, 3], True, False)
                    return float(_score(res, cert, mt, w, thr)[0])

                failures["search (truth scores higher)" if score(Tt) > score(T) + 1e-9 else "score (truth scores lower)"] += 1
    alt_table = alternatives_audit(scenarios, vectors, merge_cfg, args.alternatives) if args.alternatives else {}
    rng = np.random.default_rng(args.seed)
    cross = Counter()
    for i, sc in enumerate(scenarios):
        for j in rng.choice(len(scenarios), min(3, len(scenarios)), replace=False):
            if place_of(scenarios[j].scan_id) == place_of(sc.scan_id):
                continue
            for a in range(len(sc.fragments)):
                v, *_ = verify(i, a, int(j), int(rng.integers(len(scenarios[j].fragments))))
                cross["accepted" if v.overlaps else "refused"] += 1

    kinds = ("shares 1-2 objects", ">= 3, one uncut in both", ">= 3, one uncut in one", ">= 3, all cut in both")
    print(f"{args.dataset} {args.split}, {len(scenarios)} scenarios, seed {args.seed}, model {encoder.version}, "
          f"verdict {'learned' if verdict else 'evidence'}: "
          "fragment pairs of one scan, by what they share")
    print(f"{'pair shares':<26} {'pairs':>6} {'right T':>8} {'wrong T':>8} {'none':>6} {'accepted right':>15} "
          f"{'accepted wrong':>15} {'(links right)':>14}")
    out_rows = []
    for kind in kinds:
        got = {o: sum(table[(kind, o, acc)] for acc in (True, False)) for o in ("right", "wrong", "none")}
        acc_r, acc_w = table[(kind, "right", True)], table[(kind, "wrong", True)]
        acc_wl = table[(kind, "wrong, links right", True)]
        print(f"{kind:<26} {sum(got.values()):>6} {got['right']:>8} {got['wrong']:>8} {got['none']:>6} {acc_r:>15} "
              f"{acc_w:>15} {acc_wl:>14}")
        out_rows.append({"shares": kind, **got, "accepted_right": acc_r, "accepted_wrong": acc_w,
                         "accepted_wrong_links_right": acc_wl})
    print("wrong transforms of pairs sharing >= 3 objects:", dict(failures))
    print("pairs of different places:", dict(cross))
    for key in sorted(alt_table):
        print("alternatives:", " / ".join(key), alt_table[key])
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "model": encoder.version, "pairs": out_rows, "wrong_transform_causes": dict(failures),
                       "cross_place_pairs": dict(cross),
                       "alternatives": {" / ".join(k): v for k, v in sorted(alt_table.items())}}, f, indent=2)
    return 0


def distinct_hypotheses(src, ref, mt: np.ndarray, w: np.ndarray, config, h: int) -> list:  # noqa: ANN001
    """Up to ``h`` Registrations of the registration's search (``register_boxes``' hypotheses,
    scored exhaustively instead of by branch and bound), best score first, each finished as its
    winner is, 3 degrees or 0.3 m apart from every earlier one."""
    from sgalign_server.matching import box_registration as BR

    rc = config.registration
    R, t = BR.candidate_hypotheses(src, ref, mt, w, rc)
    first = BR._distinct_hypotheses(R, t)
    R, t = R[first], t[first]
    terms = BR._MatchTerms(src, ref, mt)
    res, _, cert = terms.residuals(R, t, True, False)
    score = BR._score(res, cert, mt, w, rc.inlier_threshold)
    out, every = [], np.arange(len(mt))
    for i in np.lexsort((np.arange(len(score)), -score))[:200]:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R[i], t[i]
        reg = BR.finish_hypothesis(T, src, ref, mt, every, w, rc, terms)
        if reg is None:
            continue
        yaw = math.atan2(reg.T[1, 0], reg.T[0, 0])
        if any(abs((yaw - math.atan2(U.T[1, 0], U.T[0, 0]) + math.pi) % (2 * math.pi) - math.pi) < math.radians(3)
               and np.linalg.norm(reg.T[:2, 3] - U.T[:2, 3]) < 0.3 for U in out):
            continue
        out.append(reg)
        if len(out) >= h:
            break
    return out


def alternatives_audit(scenarios, vectors, config, h: int) -> dict:  # noqa: ANN001
    """The ``--alternatives`` table: (shares, first hypothesis right / wrong, rank of the right one
    among the ``h``) and (shares, "judge one" / "judge all h", linked / refused, right / wrong) -> pairs."""
    from sgalign_client.geometry import invert
    from sgalign_server.matching.box_registration import node_geometry
    from sgalign_server.matching.metrics import alignment_score, registration_error
    from sgalign_server.matching.similarity import cosine_similarity
    from sgalign_server.matching.verify import (
        Verification, dual_softmax, top_k_matches, verdict_measurements, verified_assignment, verify_pair,
    )

    verdict, table = config.verdict, Counter()
    if verdict is None:
        raise SystemExit("--alternatives needs the model's learned merge verdict")
    thr = config.registration.inlier_threshold
    for i, sc in enumerate(scenarios):
        for a, b in combinations(range(len(sc.fragments)), 2):
            fa, fb = sc.fragments[a], sc.fragments[b]
            shared = {n.id for n in fa.nodes} & {n.id for n in fb.nodes}
            if len(shared) < 2:
                continue
            ga, gb = node_geometry(fa), node_geometry(fb)
            va, vb = vectors[(i, a)], vectors[(i, b)]
            sim = cosine_similarity(va, vb)
            truth = invert(sc.T_scan_from_fragment[b]) @ sc.T_scan_from_fragment[a]
            rows = [k for k, n in enumerate(fa.nodes) if n.id in shared and ga.placed[k]]

            def right(T: np.ndarray) -> bool:
                return registration_error(T, truth, ga.centres[rows]).success

            kind = "shares 2" if len(shared) == 2 else "shares >= 3"
            v = verify_pair(fa, fb, sim, config, src_embeddings=va, ref_embeddings=vb, src_geometry=ga, ref_geometry=gb)
            cands = tuple(m for m in top_k_matches(sim, config.top_k, config.min_candidate_similarity)
                          if ga.placed[m.source] and gb.placed[m.reference])
            if not cands:
                continue
            mt = np.array([[m.source, m.reference] for m in cands], dtype=np.int64)
            distinct = dual_softmax(sim, config.temperature)
            judged = []
            for reg in distinct_hypotheses(ga, gb, mt, np.maximum(distinct[mt[:, 0], mt[:, 1]], 1e-3), config, h):
                T = np.asarray(reg.T)
                ver = tuple(verified_assignment(T, ga, gb, sim, thr, config.min_similarity))
                x, _ = verdict_measurements(Verification(cands, ver, reg, v.alignment_score,
                                                         float(sum(distinct[m.source, m.reference] for m in ver)), False),
                                            fa, fb, ga, gb, sim, alignment_score(vb, va), config)
                judged.append((right(T), float(verdict.probability(x[None])[0]), len(ver)))
            first_right = v.registration is not None and right(np.asarray(v.registration.T))
            rank = next((str(k + 1) for k, j in enumerate(judged) if j[0]), "none")
            table[(kind, "first right" if first_right else "first wrong", f"right at rank {rank}")] += 1
            table[(kind, "judge one", "linked" if v.overlaps else "refused", "right" if first_right else "wrong")] += 1
            if judged:
                k = max(range(len(judged)), key=lambda j: (judged[j][1], -j))
                linked = judged[k][1] >= verdict.threshold and judged[k][2] >= verdict.min_verified
                table[(kind, f"judge all {h}", "linked" if linked else "refused",
                       "right" if judged[k][0] else "wrong")] += 1
    return dict(table)


if __name__ == "__main__":
    sys.exit(main())
