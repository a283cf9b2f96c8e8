"""``sgalign-server evaluate --task merge``: multi-robot scenarios through the merge pipeline (issue 5).

Each scan (ScanNet layouts of the held-out split, the scene0000 points, or synthetic rooms) is cut
into 3 to 5 overlapping fragments, each in its own random frame
(:func:`sgalign_server.data.scenarios.cut_scenario`); the requested modalities are kept, the
derivable ones derived per fragment after cropping. The fragments of a scan are added one by one
to a fresh :class:`~sgalign_server.matching.global_map.MapState` and scored:

* pairwise merge precision / recall: over pairs of nodes of different fragments, "same cluster"
  against "same ground-truth object id" (pooled over scenarios);
* the share of fragments given a pose in the map frame, and the median rotation (degrees) and
  translation (metres) errors of those poses against the truth (first fragment = map frame);
* a mixed map: the fragments of the first ``mixed_scans`` scenarios of distinct places (ScanNet
  rescans of one room count as one place) added to ONE map (interleaved); any cluster spanning two
  places is a false merge across scans (the figure must be 0);
* what the data leaves reachable (:func:`reachable_recall`, no model involved): the pair recall
  of a merger that linked, with the true transform, exactly the fragment pairs sharing at least
  three objects of which one keeps a face of its box in both fragments.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from itertools import combinations
from typing import Sequence

import numpy as np

from sgalign_client.fragment import Fragment
from sgalign_client.geometry import invert, rotation_error_deg
from sgalign_client.modalities import parse_modalities
from sgalign_server.data.scenarios import Scenario, cut_scenario
from sgalign_server.encoding import FragmentEncoder, merge_verdict
from sgalign_server.matching.global_map import MapState, MergeConfig

MERGE_DATASETS = ("synthetic", "scannet-layouts", "scannet-points")


@dataclass(frozen=True)
class MergeCounts:
    """Pairwise merge counts: predicted pairs, true pairs and their intersection."""

    predicted: int = 0
    true: int = 0
    correct: int = 0

    def __add__(self, other: "MergeCounts") -> "MergeCounts":
        return MergeCounts(self.predicted + other.predicted, self.true + other.true, self.correct + other.correct)

    @property
    def precision(self) -> float | None:
        return self.correct / self.predicted if self.predicted else None

    @property
    def recall(self) -> float | None:
        return self.correct / self.true if self.true else None


def pair_counts(state: MapState, truth: dict[tuple[str, int], object]) -> MergeCounts:
    """Pairwise counts over node pairs of different fragments; ``truth[(fragment, index)]`` is the
    node's ground-truth object (nodes absent from ``truth`` never form a true pair)."""
    clusters = state.clusters()
    predicted = correct = 0
    for cl in clusters:
        for a, b in combinations(cl, 2):
            predicted += 1
            ta, tb = truth.get((a.fragment, a.index)), truth.get((b.fragment, b.index))
            correct += int(ta is not None and ta == tb)
    by_object: dict[object, set[str]] = {}
    count: dict[object, int] = {}
    for (frag, _), obj in truth.items():
        by_object.setdefault(obj, set()).add(frag)
        count[obj] = count.get(obj, 0) + 1
    true = sum(math.comb(count[o], 2) for o in count)
    return MergeCounts(predicted, true, correct)


def _scans(dataset: str, opts) -> list[Fragment]:
    from sgalign_server import evaluate as E

    root = E.data_root()
    if dataset == "synthetic":
        from sgalign_server.data.synthetic import generate_scenes

        return generate_scenes(max(opts.n_pairs, 4), opts.seed)
    if dataset == "scannet-layouts":
        scans, _ = E._load_layout_scans(opts.data or root / "scannet-layouts" / "train", opts.split)
        return scans
    from sgalign_client.io.scannet import load_scannet_points

    folder = opts.data or root / "scannet-scene0000"
    layouts = opts.layouts or root / "scannet-layouts" / "train"
    out = []
    for npz in E._sorted_files(folder, ".npz"):
        layout = layouts / f"{npz.stem}.json"
        out.append(load_scannet_points(npz, layout if layout.exists() else None))
    return out


def make_scenarios(scans: Sequence[Fragment], n: int, seed: int, letters: frozenset[str], dataset: str,
                   transform: str = "random") -> list[Scenario]:
    """``n`` scenarios (scans reused in turn when there are fewer), 3 to 5 fragments each, with
    ``letters`` kept and the derivable ones derived per fragment."""
    from sgalign_server import evaluate as E

    rng = np.random.default_rng(seed)
    derive = E._to_derive(letters, list(scans), dataset)
    out = []
    for i in range(n):
        scan = scans[i % len(scans)]
        sc = cut_scenario(scan, int(rng.integers(3, 6)), rng, transform=transform)
        frags = tuple(E._safe_derive(f, derive, rng).with_modalities(letters) if derive else f.with_modalities(letters)
                      for f in sc.fragments)
        out.append(Scenario(f"{sc.scan_id}#{i}", frags, sc.T_scan_from_fragment))
    return out


def _pose_errors(state: MapState, sc: Scenario, names: list[str]) -> tuple[int, list[float], list[float]]:
    poses = state.poses()
    posed, rot, trans = 0, [], []
    T0 = sc.T_scan_from_fragment[0]
    for i, name in enumerate(names):
        if not poses.in_map_frame(name):
            continue
        posed += 1
        if i == 0:
            continue  # the anchor: identity by definition
        truth = invert(T0) @ sc.T_scan_from_fragment[i]
        est = np.asarray(poses.poses[name])
        rot.append(rotation_error_deg(est[:3, :3], truth[:3, :3]))
        trans.append(float(np.linalg.norm(est[:3, 3] - truth[:3, 3])))
    return posed, rot, trans


#: Box sizes (metres, per dimension) within which a fragment's box is the scan's box: not cut.
UNCUT_TOLERANCE_M = 0.01


def _uncut(node, full_size: np.ndarray | None) -> bool:
    if node.box is None or full_size is None:
        return False
    size = np.asarray(node.box.size, dtype=np.float64)
    return bool(np.allclose(np.sort(size[:2]), np.sort(full_size[:2]), atol=UNCUT_TOLERANCE_M)
                and abs(size[2] - full_size[2]) <= UNCUT_TOLERANCE_M)


def scan_box_sizes(scan: Fragment) -> dict[str, np.ndarray]:
    """Object id -> float64 (3,) box size in the whole scan (what an uncut crop keeps)."""
    return {n.id: np.asarray(n.box.size, dtype=np.float64) for n in scan.nodes if n.box is not None}


def uncut_in(full: dict[str, np.ndarray], a: dict, b: dict, shared) -> list[tuple[bool, bool]]:  # noqa: ANN001
    """Per shared object id (of the nodes by id ``a`` and ``b`` of two fragments): whether its box
    is uncut in the first and in the second fragment."""
    return [(_uncut(a[j], full.get(j)), _uncut(b[j], full.get(j))) for j in shared]


def reachable_recall(scenarios: Sequence[Scenario], scans: Sequence[Fragment], min_shared: int = 3) -> dict:
    """The pairwise merge recall of ``scenarios`` (scenario i cut from ``scans[i % len(scans)]``,
    as :func:`make_scenarios` does) that a merger would reach by linking, with the true transform,
    exactly the fragment pairs that meet a condition, from the data alone.

    Fragments join through those links (a merger associates every pair of one component) and the
    true node pairs whose fragments end up joined are counted. These are reference points, not
    strict bounds: two shared objects can fix a yaw and a translation, and two objects cut on
    both sides can still keep one common face, so a merger may link pairs outside a condition.
    Conditions:

    * ``shared``: the pair shares at least ``min_shared`` objects;
    * ``face_kept``: ... and one of them is uncut (its box equals the scan's) in at least one of the two
      fragments. An object cut by both fragments' slab edges (a wall or a floor running through
      the whole overlap band) keeps no common face along the cut, so boxes alone leave the shift
      along the cut open; if every shared object is such, nothing in the pair fixes it;
    * ``uncut_in_both``: ... and one of them is uncut in both fragments.
    """
    names = {"shared": None, "face_kept": "either", "uncut_in_both": "both"}
    hit = dict.fromkeys(names, 0)
    total = 0
    for i, sc in enumerate(scenarios):
        full = scan_box_sizes(scans[i % len(scans)])
        frags = [{n.id: n for n in f.nodes} for f in sc.fragments]
        m = len(frags)
        pairs = [(a, b, set(frags[a]) & set(frags[b])) for a, b in combinations(range(m), 2)]
        total += sum(len(sh) for _, _, sh in pairs)
        for name, need in names.items():
            parent = list(range(m))

            def root(x: int) -> int:
                while parent[x] != x:
                    x = parent[x]
                return x

            for a, b, sh in pairs:
                if len(sh) < min_shared:
                    continue
                if need is not None:
                    kept = uncut_in(full, frags[a], frags[b], sh)
                    if not any((x and y) if need == "both" else (x or y) for x, y in kept):
                        continue
                parent[root(a)] = root(b)
            hit[name] += sum(len(sh) for a, b, sh in pairs if root(a) == root(b))
    return {"min_shared": min_shared, **{name: (hit[name] / total if total else None) for name in names}}


@dataclass(frozen=True)
class ScenarioMap:
    """One scenario's fragments added in order to a fresh map (:func:`replay_scenario`)."""

    state: MapState
    names: list[str]  # the fragments' names in the map, "scenario/k"
    placements: list  # what MapState.add returned, per fragment (global_map.Placement)
    vectors: list[np.ndarray]  # the fragments' embeddings
    add_seconds: float  # spent in MapState.add (the encoding not counted)


def replay_scenario(s_i: int, sc: Scenario, encoder: FragmentEncoder, config: MergeConfig) -> ScenarioMap:
    """Scenario ``s_i``'s fragments encoded and added one by one to a fresh map, as every merge
    figure (and the merge audits, scripts/merge_*_audit.py) sees them."""
    state, names = MapState(config), [f"{s_i}/{k}" for k in range(len(sc.fragments))]
    placements, vectors, seconds = [], [], 0.0
    for k, (name, frag) in enumerate(zip(names, sc.fragments)):
        vec = np.asarray(encoder.encode(frag), dtype=np.float32)
        t0 = time.perf_counter()
        placements.append(state.add(name, frag, vec, order_key=f"{s_i:06d}/{k:02d}"))
        seconds += time.perf_counter() - t0
        vectors.append(vec)
    return ScenarioMap(state, names, placements, vectors, seconds)


def evaluate_scenarios(scenarios: Sequence[Scenario], encoder: FragmentEncoder, config: MergeConfig,
                       mixed_scans: int = 20) -> dict:
    """Every merge figure for ``scenarios`` (a JSON-ready dict)."""
    counts, posed, total, rot, trans, per = MergeCounts(), 0, 0, [], [], []
    t_add, n_add = 0.0, 0
    vectors: dict[tuple[int, int], np.ndarray] = {}
    for s_i, sc in enumerate(scenarios):
        m = replay_scenario(s_i, sc, encoder, config)
        state, names = m.state, m.names
        vectors.update({(s_i, k): vec for k, vec in enumerate(m.vectors)})
        t_add, n_add = t_add + m.add_seconds, n_add + len(names)
        truth = {(name, j): n.id for name, frag in zip(names, sc.fragments) for j, n in enumerate(frag.nodes)}
        c = pair_counts(state, truth)
        counts = counts + c
        p, r_err, t_err = _pose_errors(state, sc, names)
        posed, total, rot, trans = posed + p, total + len(names), rot + r_err, trans + t_err
        per.append({"scenario": sc.scan_id, "fragments": len(names), "posed": p, "precision": c.precision,
                    "recall": c.recall, "links": len(state.links)})
    mixed = _mixed_map(_distinct_places(scenarios, mixed_scans), vectors, config)
    return {
        "scenarios": len(scenarios), "fragments": total,
        "merge_precision": counts.precision, "merge_recall": counts.recall,
        "merge_pairs": {"predicted": counts.predicted, "true": counts.true, "correct": counts.correct},
        "posed_share": posed / total if total else None,
        "median_pose_rotation_deg": float(np.median(rot)) if rot else None,
        "median_pose_translation_m": float(np.median(trans)) if trans else None,
        "pose_success_0.1m_2deg": (float(np.mean([(r <= 2.0) and (t <= 0.1) for r, t in zip(rot, trans)]))
                                   if rot else None),
        "mixed_map": mixed,
        "add_ms_per_fragment": 1000.0 * t_add / max(n_add, 1),
        "per_scenario": per,
    }


def place_of(scan_id: str) -> str:
    """The physical place a scan shows: ScanNet's ``sceneXXXX_NN`` rescans of one room share
    ``sceneXXXX`` (merging them is right, so a mixed map must not hold two of them)."""
    base = scan_id.split("#")[0]
    head, _, tail = base.rpartition("_")
    return head if head.startswith("scene") and tail.isdigit() else base


def _distinct_places(scenarios: Sequence[Scenario], n: int) -> list[tuple[int, Scenario]]:
    seen, out = set(), []
    for i, sc in enumerate(scenarios):
        if place_of(sc.scan_id) not in seen and len(out) < n:
            seen.add(place_of(sc.scan_id))
            out.append((i, sc))
    return out


def _mixed_map(chosen: Sequence[tuple[int, Scenario]], vectors: dict, config: MergeConfig) -> dict:
    """All fragments of the ``chosen`` (index, scenario) in one map, interleaved; clusters spanning
    two places are false merges."""
    state = MapState(config)
    truth, scan_of = {}, {}
    scenarios = dict(chosen)
    order = sorted(((k, s_i) for s_i, sc in chosen for k in range(len(sc.fragments))))
    for k, s_i in order:
        sc = scenarios[s_i]
        name = f"{s_i}/{k}"
        state.add(name, sc.fragments[k], vectors[(s_i, k)], order_key=f"{s_i:06d}/{k:02d}")
        scan_of[name] = place_of(sc.scan_id)
        truth.update({(name, j): (sc.scan_id, n.id) for j, n in enumerate(sc.fragments[k].nodes)})
    cross = sum(1 for cl in state.clusters() if len({scan_of[r.fragment] for r in cl}) > 1)
    cross_links = sum(1 for lk in state.links if scan_of[lk.source] != scan_of[lk.reference])
    c = pair_counts(state, truth)
    return {"scans": len(chosen), "fragments": len(order),
            "false_merges_across_scans": cross, "links_across_scans": cross_links,
            "merge_precision": c.precision, "merge_recall": c.recall}


def merge_config(verdict, seed: int, mode: str = "yaw") -> MergeConfig:  # noqa: ANN001 - a verdict or None
    """The merge settings ``evaluate --task merge`` uses: the defaults, with ``verdict`` (None: the
    evidence rules) and the registration in ``mode`` seeded by ``seed``."""
    base = MergeConfig()
    return replace(base, verify=replace(base.verify, verdict=verdict,
                                        registration=replace(base.verify.registration, mode=mode, seed=seed)))


@dataclass(frozen=True)
class MergeSetup:
    """What ``evaluate --task merge`` builds before it merges (:func:`merge_setup`)."""

    encoder: FragmentEncoder
    scans: list[Fragment]
    scenarios: list[Scenario]
    letters: frozenset[str]
    verdict: object  # the learned verdict in use, or None (the evidence rules)
    config: MergeConfig


def merge_setup(opts) -> MergeSetup:  # noqa: ANN001 - sgalign_server.evaluate.EvalOptions
    """The seeds set, the encoder, the scans, the scenarios and the merge settings of ``opts``
    (``n_pairs`` is the number of scenarios), as ``evaluate --task merge`` and the merge audits
    (scripts/merge_*_audit.py) use them."""
    from sgalign_server import evaluate as E
    from sgalign_server.data.protocol import set_seed

    if opts.dataset not in MERGE_DATASETS:
        raise ValueError(f"--dataset: {opts.dataset!r} has no merge scenarios; choose from {', '.join(MERGE_DATASETS)}")
    if opts.merge_verdict not in ("model", "evidence"):
        raise ValueError(f"--merge-verdict: {opts.merge_verdict!r}; choose model or evidence")
    set_seed(opts.seed)
    encoder = E.load_matcher(opts.model)
    letters = parse_modalities(opts.modalities or E.DEFAULT_MODALITIES[opts.dataset])
    scans = _scans(opts.dataset, opts)
    scenarios = make_scenarios(scans, opts.n_pairs, opts.seed, letters, opts.dataset, opts.transform)
    verdict = merge_verdict(encoder) if opts.merge_verdict == "model" else None
    config = merge_config(verdict, opts.seed, "se3" if opts.transform == "so3" else "yaw")
    return MergeSetup(encoder, scans, scenarios, letters, verdict, config)


def audit_setup(description: str, argv: list[str] | None) -> tuple[object, MergeSetup]:
    """The merge audits' command line (``--split --scenarios --seed --model``) parsed, and the
    :func:`merge_setup` of ``evaluate --task merge --dataset scannet-layouts`` with those values."""
    import argparse

    from sgalign_server import evaluate as E

    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--split", default="validation")
    ap.add_argument("--scenarios", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--model", default="shipped")
    args = ap.parse_args(argv)
    return args, merge_setup(E.EvalOptions(dataset="scannet-layouts", split=args.split, n_pairs=args.scenarios,
                                           seed=args.seed, model=args.model))


def run_merge_evaluation(opts, command: str = "") -> dict:
    """The merge task of ``sgalign-server evaluate`` (``opts``: :class:`sgalign_server.evaluate.EvalOptions`;
    ``n_pairs`` is the number of scenarios)."""
    t0 = time.perf_counter()
    m = merge_setup(opts)
    result = evaluate_scenarios(m.scenarios, m.encoder, m.config)
    result["reachable_recall"] = reachable_recall(m.scenarios, m.scans)
    head = {"dataset": opts.dataset, "task": "merge", "modalities": "".join(sorted(m.letters, key="PMSTR".index)),
            "model": {"name": m.encoder.name, "version": m.encoder.version}, "seed": opts.seed,
            "merge_verdict": f"learned (threshold {m.verdict.threshold})" if m.verdict else "evidence",
            "transform": opts.transform, "scans": len(m.scans), "command": command}
    return {**head, **result, "seconds": round(time.perf_counter() - t0, 3)}
