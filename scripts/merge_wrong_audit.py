"""Where the merge's precision goes: every node pair the map puts into one cluster that joins two
different objects, classified by why.

``sgalign-server evaluate --task merge`` counts pairwise precision; this builds the same maps (same
dataset, split, count, seed, model and learned verdict; ScanNet layouts) and, for each wrong pair
(two nodes of one cluster, in fragments i and j of one scenario, of different objects), says:

* how far off the relative pose of the two fragments is at the first node (under 0.2 m: right;
  under 1 m: off, the slide along a cut that box-only fragments allow; else wrong: a wrong link);
* whether the two nodes carry the same label (look-alikes) or not;
* whether the first node's own object is in the other fragment at all.

It also lists the scenarios that hold the wrong pairs. The companion of ``merge_miss_audit.py``.

    .venv/bin/python scripts/merge_wrong_audit.py [--split validation] [--scenarios 200] [--seed 0]
"""

from __future__ import annotations

import collections
from itertools import combinations

import numpy as np


def main(argv: list[str] | None = None) -> int:
    from sgalign_client.geometry import invert
    from sgalign_server.evaluate_merge import audit_setup, replay_scenario

    args, m = audit_setup(__doc__.split("\n\n")[0], argv)
    counts: collections.Counter = collections.Counter()
    where: collections.Counter = collections.Counter()
    predicted = 0
    for s_i, sc in enumerate(m.scenarios):
        replayed = replay_scenario(s_i, sc, m.encoder, m.config)
        state, names = replayed.state, replayed.names
        poses, index = state.poses(), {name: k for k, name in enumerate(names)}
        for cluster in state.clusters():
            for a, b in combinations(cluster, 2):
                predicted += 1
                i, j = index[a.fragment], index[b.fragment]
                na, nb = sc.fragments[i].nodes[a.index], sc.fragments[j].nodes[b.index]
                if na.id == nb.id:
                    continue
                where[sc.scan_id] += 1
                truth = invert(sc.T_scan_from_fragment[j]) @ sc.T_scan_from_fragment[i]  # i -> j
                est = np.linalg.solve(np.asarray(poses.poses[b.fragment]), np.asarray(poses.poses[a.fragment]))
                c = np.asarray(na.box.center) if na.box is not None else np.zeros(3)
                off = float(np.linalg.norm((est[:3, :3] @ c + est[:3, 3]) - (truth[:3, :3] @ c + truth[:3, 3])))
                pose = "pose right" if off < 0.2 else "pose off by 0.2-1 m" if off < 1.0 else "pose wrong"
                label = "same label" if na.label == nb.label else "other labels"
                partner = ("its object in the other fragment" if any(n.id == na.id for n in sc.fragments[j].nodes)
                           else "its object not in the other fragment")
                counts[f"{pose}, {label}, {partner}"] += 1
    wrong = sum(counts.values())
    print(f"{args.split}, {args.scenarios} scenarios, seed {args.seed}: {predicted} merged node pairs, {wrong} wrong "
          f"(precision {1 - wrong / max(predicted, 1):.4f})")
    for why, n in counts.most_common():
        print(f"{n:6d}  {why}")
    print(f"in {len(where)} scenarios; most: " + ", ".join(f"{s} {n}" for s, n in where.most_common(5)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
