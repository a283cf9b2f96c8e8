"""Where the merge's recall goes: every true node pair of the merge scenarios that the map does not
put into one cluster, classified by why.

``sgalign-server evaluate --task merge`` counts pairwise recall; this builds the same maps (same
dataset, split, count, seed, model and learned verdict) and, for each missed pair (two nodes of
one object in two fragments of one scenario, not in one cluster), says which of these holds:

* the two fragments ended in different pose components, and the verification of the pair (made
  when the later one was added) was: not made (the pair was not among the candidates), made with
  no transform, made with a wrong or a right transform (RMSE of the shared objects' box centres
  under it against the truth, 0.2 m) that the verdict refused; by how many objects the pair shares;
* the fragments are in one component but their relative pose is wrong (a node's box centre lands
  more than 0.2 m from where the truth puts it);
* the relative pose is right, yet the nodes are not linked: one of them is in a cluster with
  another node of the other fragment, in other clusters, or in none.

    .venv/bin/python scripts/merge_miss_audit.py [--split validation] [--scenarios 200] [--seed 0]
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
    total = 0
    for s_i, sc in enumerate(m.scenarios):
        replayed = replay_scenario(s_i, sc, m.encoder, m.config)
        state, names = replayed.state, replayed.names
        checked = {(lk.source, lk.reference): lk.verification
                   for placed in replayed.placements for lk in placed.checked}
        cluster_of = {(r.fragment, r.index): g for g in state.clusters() for r in g}
        poses = state.poses()
        for i, j in combinations(range(len(names)), 2):
            fi, fj = sc.fragments[i], sc.fragments[j]
            at_j = {n.id: q for q, n in enumerate(fj.nodes)}
            truth = invert(sc.T_scan_from_fragment[j]) @ sc.T_scan_from_fragment[i]  # i -> j
            same = poses.components[names[i]] == poses.components[names[j]]
            est = np.linalg.solve(np.asarray(poses.poses[names[j]]), np.asarray(poses.poses[names[i]])) if same else None
            for p, node in enumerate(fi.nodes):
                q = at_j.get(node.id)
                if q is None:
                    continue
                total += 1
                a, b = (names[i], p), (names[j], q)
                if a in cluster_of and b in {(r.fragment, r.index) for r in cluster_of[a]}:
                    continue
                counts[_why(est, truth, node, names, i, j, fi, at_j, checked, cluster_of, a, b)] += 1
    missed = sum(counts.values())
    print(f"{args.split}, {args.scenarios} scenarios, seed {args.seed}: {total} true node pairs, {missed} missed "
          f"(recall {1 - missed / max(total, 1):.4f})")
    for why, n in counts.most_common():
        print(f"{n:6d}  {why}")
    return 0


def _why(est, truth, node, names, i, j, fi, at_j, checked, cluster_of, a, b) -> str:  # noqa: ANN001
    if est is None:
        v = checked.get((names[i], names[j]))
        if v is None:
            return "different components: the pair was not verified (not a candidate)"
        if v.registration is None:
            return "different components: verified, no transform"
        T = np.asarray(v.registration.T)
        shared = np.array([np.asarray(n.box.center) for n in fi.nodes if n.id in at_j and n.box is not None])
        err = np.sqrt(np.mean(np.sum((shared @ T[:3, :3].T + T[:3, 3] - (shared @ truth[:3, :3].T + truth[:3, 3])) ** 2,
                                     axis=1))) if len(shared) else np.inf
        n_shared = len(shared) if len(shared) < 5 else "5+"
        return (f"different components: {'right' if err < 0.2 else 'wrong'} transform refused, "
                f"{n_shared} shared objects")
    c = np.asarray(node.box.center) if node.box is not None else np.zeros(3)
    if np.linalg.norm((est[:3, :3] @ c + est[:3, 3]) - (truth[:3, :3] @ c + truth[:3, 3])) > 0.2:
        return "one component, wrong relative pose"
    if any(r.fragment == names[j] for r in cluster_of.get(a, ())) or any(r.fragment == names[i] for r in cluster_of.get(b, ())):
        return "right relative pose: linked to another node of the other fragment"
    if a in cluster_of or b in cluster_of:
        return "right relative pose: in other clusters"
    return "right relative pose: neither linked"


if __name__ == "__main__":
    raise SystemExit(main())
