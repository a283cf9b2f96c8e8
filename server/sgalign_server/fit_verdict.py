"""``sgalign-server fit-verdict``: fit the learned merge verdict (matching/verdict.py) for an encoder.

Examples: merge scenarios (:func:`sgalign_server.evaluate_merge.make_scenarios`) cut from the
ScanNet layouts *train* split (never validation or test scans) and from synthetic rooms of another
seed than ``evaluate``'s. Every pair of fragments of one scenario, and each fragment against one
fragment of each of three other places, is verified with the merge's verification; every pair the
registration puts into one frame is an example, labelled (``label="links"``, the default) right
when the transform is right (RMSE of the shared objects' centres < 0.2 m) or when the node links
the merge would draw under it are right (:data:`LABELS`); fragments of different places are never
right. The verdict is boosted trees (``--kind trees``, the default:
:func:`~sgalign_server.matching.verdict.fit_tree_verdict`) or a logistic regression (``--kind
logistic``), whose L2 weight is chosen by 5-fold cross-validation over the training scenarios
(:func:`~sgalign_server.matching.verdict.choose_l2`); the record keeps both kinds' held-out log loss.

The decision threshold is chosen on the merge scenarios of ScanNet layouts validation scans, of one
scenario seed or several (``--validation-seeds``; each seed cuts other fragments from the scans and
builds its own mixed map of distinct places): among :data:`THRESHOLDS`, the one with the highest
pairwise merge recall whose precision over all the seeds' node pairs is at least ``min_precision``
and whose mixed maps have no false merge (the highest precision when none qualifies), with the
model's ``min_verified`` (``--min-verified``, default 2). The test split is not looked at.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, replace
from itertools import combinations
from typing import Callable, Sequence

import numpy as np

from sgalign_client.geometry import invert
from sgalign_server.data.scenarios import Scenario
from sgalign_server.encoding import FragmentEncoder
from sgalign_server.matching.box_registration import node_geometry
from sgalign_server.matching.global_map import MergeConfig
from sgalign_server.matching.metrics import alignment_score, registration_error
from sgalign_server.matching.similarity import cosine_similarity
from sgalign_server.matching.verdict import TreeVerdict, VerdictModel
from sgalign_server.matching.verify import (
    MERGE_VERIFY, VerifyConfig, geometric_assignment, verdict_measurements, verify_pair,
)

#: How an example is labelled right: "transform", the transform's RMSE over the shared objects'
#: centres < 0.2 m (the registration success of ``evaluate``); "links", that, or an RMSE < 1 m
#: under which the merge's geometric association (``MergeConfig().associate``, seeded with the
#: verified matches) draws at least 3 node links of which at least 90 % join the same object: what
#: pairwise merge precision and recall count, even where a pair of box-only crops leaves the shift
#: along the cut undetermined.
LABELS = ("transform", "links")
LINKS_MIN = 3
LINKS_PRECISION = 0.9
LINKS_MAX_RMSE = 1.0
THRESHOLDS = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.5, 0.6)
#: Other places each scenario's fragments are verified against (negatives).
CROSS_PLACES = 3


@dataclass(frozen=True)
class Examples:
    X: np.ndarray  # float64 (n, len(FEATURES))
    y: np.ndarray  # float64 (n,) 1 = right (by the label: LABELS)
    groups: np.ndarray  # int64 (n,) the scenario of each example (distinct across collect()'s sources)
    counts: Counter  # ("same place" | "other place", "right" | "wrong") -> examples; "unregistered" pairs


def measuring_config(config: VerifyConfig = MERGE_VERIFY, seed: int = 0) -> VerifyConfig:
    """``config`` with every hand-set verdict knob off (the registration and candidates unchanged),
    so every registered pair is measured."""
    return replace(config, verdict=None, min_verified=0, min_evidence=0.0, max_conflict_share=1.0,
                   max_unseen_share=1.0, registration=replace(config.registration, seed=seed))


def links_right(T: np.ndarray, rmse: float, fa, fb, ga, gb, sim: np.ndarray, verified) -> bool:  # noqa: ANN001
    """The "links" rule of :data:`LABELS` for a transform ``T`` (4, 4) of fragment ``fa`` onto ``fb``
    (same scan: node ids name the objects) whose RMSE over the shared objects is ``rmse``: under
    1 m, and the merge's association (seeded with the ``verified`` matches) draws at least
    :data:`LINKS_MIN` node links, at least :data:`LINKS_PRECISION` of them between one object."""
    if not rmse < LINKS_MAX_RMSE:
        return False
    links = geometric_assignment(T, ga, gb, sim, [n.label for n in fa.nodes], [n.label for n in fb.nodes],
                                 MergeConfig().associate, preferred=verified)
    good = sum(fa.nodes[m.source].id == fb.nodes[m.reference].id for m in links)
    return len(links) >= LINKS_MIN and good >= LINKS_PRECISION * len(links)


def pair_examples(scenarios: Sequence[Scenario], vectors: Callable[[int, int], np.ndarray],
                  config: VerifyConfig, seed: int, which: Sequence[int] | None = None,
                  progress: Callable[[int, int], None] | None = None, label: str = "links") -> Examples:
    """The examples of the scenarios ``which`` (default all); ``vectors(i, k)`` gives the node
    embeddings of fragment ``k`` of scenario ``i``; ``progress(done, total)`` after each scenario;
    ``label`` one of :data:`LABELS`."""
    from sgalign_server.evaluate_merge import place_of

    if label not in LABELS:
        raise ValueError(f"label must be one of {', '.join(LABELS)}, got {label!r}")
    cfg = measuring_config(config, seed)
    geometry: dict[tuple[int, int], object] = {}

    def geom(i: int, k: int):  # noqa: ANN202
        if (i, k) not in geometry:
            geometry[(i, k)] = node_geometry(scenarios[i].fragments[k])
        return geometry[(i, k)]

    X, y, groups, counts = [], [], [], Counter()

    def add(i: int, a: int, j: int, b: int) -> None:
        fa, fb = scenarios[i].fragments[a], scenarios[j].fragments[b]
        ga, gb = geom(i, a), geom(j, b)
        va, vb = vectors(i, a), vectors(j, b)
        sim = cosine_similarity(va, vb)
        v = verify_pair(fa, fb, sim, cfg, src_embeddings=va, ref_embeddings=vb, src_geometry=ga, ref_geometry=gb)
        if v.registration is None:
            counts["unregistered"] += 1
            return
        x, _ = verdict_measurements(v, fa, fb, ga, gb, sim, alignment_score(vb, va), cfg)
        right = False
        if i == j:
            rows = {n.id: r for r, n in enumerate(fa.nodes)}
            shared = [rows[n.id] for n in fb.nodes if n.id in rows and ga.placed[rows[n.id]]]
            if shared:
                sc = scenarios[i]
                truth = invert(sc.T_scan_from_fragment[b]) @ sc.T_scan_from_fragment[a]
                T = np.asarray(v.registration.T)
                err = registration_error(T, truth, ga.centres[shared])
                right = err.success
                if not right and label == "links":
                    right = links_right(T, err.rmse, fa, fb, ga, gb, sim, v.verified)
        X.append(x)
        y.append(float(right))
        groups.append(i)
        counts[("same place" if i == j else "other place", "right" if right else "wrong")] += 1

    todo = list(range(len(scenarios)) if which is None else which)
    for done, i in enumerate(todo, 1):
        rng = np.random.default_rng([seed, i])
        sc = scenarios[i]
        for a, b in combinations(range(len(sc.fragments)), 2):
            add(i, a, i, b)
        for j in rng.choice(len(scenarios), min(CROSS_PLACES, len(scenarios)), replace=False):
            j = int(j)
            if place_of(scenarios[j].scan_id) == place_of(sc.scan_id):
                continue
            for a in range(len(sc.fragments)):
                add(i, a, j, int(rng.integers(len(scenarios[j].fragments))))
        if progress is not None:
            progress(done, len(todo))
    n = len(X)
    return Examples(np.asarray(X, dtype=np.float64).reshape(n, -1), np.asarray(y), np.asarray(groups, dtype=np.int64),
                    counts)


def merge_scenarios(dataset: str, split: str, n: int, seed: int, data=None,  # noqa: ANN001 - a Path
                    modalities: str | None = None) -> list[Scenario]:
    """``n`` merge scenarios of ``dataset`` with ``modalities`` kept (default: the dataset's own)."""
    from sgalign_client.modalities import parse_modalities
    from sgalign_server import evaluate as E
    from sgalign_server.evaluate_merge import _scans, make_scenarios

    opts = E.EvalOptions(dataset=dataset, split=split, n_pairs=n, seed=seed,
                         data=data if dataset != "synthetic" else None)
    return make_scenarios(_scans(dataset, opts), n, seed, parse_modalities(modalities or E.DEFAULT_MODALITIES[dataset]),
                          dataset)


class _Encoded:
    """An encoder's node embeddings, each fragment encoded once (an encoder itself: ``encode``),
    kept with the fragment object they belong to."""

    def __init__(self, encoder: FragmentEncoder):
        self.encoder, self.name, self.version, self.dim = encoder, encoder.name, encoder.version, encoder.dim
        self._cache: dict[int, tuple[object, np.ndarray]] = {}

    def encode(self, fragment) -> np.ndarray:  # noqa: ANN001 - a Fragment
        hit = self._cache.get(id(fragment))
        if hit is None or hit[0] is not fragment:
            hit = (fragment, np.asarray(self.encoder.encode(fragment), dtype=np.float32))
            self._cache[id(fragment)] = hit
        return hit[1]

    def of(self, scenarios: Sequence[Scenario]) -> Callable[[int, int], np.ndarray]:
        """``vectors(i, k)`` for :func:`pair_examples`: fragment ``k`` of scenario ``i``."""
        return lambda i, k: self.encode(scenarios[i].fragments[k])


def _examples_job(job: tuple) -> Examples:
    """One worker's share: (dataset, split, n, seed, model, part, parts, data folder, label, modalities)."""
    from sgalign_server import evaluate as E
    from sgalign_server.process_tuning import keep_freed_memory, one_blas_thread

    dataset, split, n, seed, model, part, parts, data, label, modalities = job
    keep_freed_memory()
    one_blas_thread()
    scenarios = merge_scenarios(dataset, split, n, seed, data, modalities)
    vectors = _Encoded(E.load_matcher(model)).of(scenarios)
    def report(done: int, total: int) -> None:
        if done % 25 == 0 or done == total:
            print(f"  {dataset} part {part + 1}/{parts}: {done}/{total} scenarios", flush=True)

    return pair_examples(scenarios, vectors, MERGE_VERIFY, seed, which=range(part, len(scenarios), parts),
                         progress=report, label=label)


def collect(sources: Sequence[tuple], seed: int, model: str, workers: int = 1,
            progress: Callable[[str], None] = print, data=None,  # noqa: ANN001 - a Path
            label: str = "links") -> Examples:
    """The examples of every (dataset, split, scenarios[, modalities]) in ``sources``, in ``workers``
    processes (``data``: the layouts folder, default the shared data's; ``label``: see :data:`LABELS`;
    ``modalities``: kept in the scenarios, default the dataset's own)."""
    sources = [tuple(src) + (None,) * (4 - len(src)) for src in sources]
    jobs = [(d, s, n, seed, model, part, workers, data, label, m) for d, s, n, m in sources for part in range(workers)]
    source_of = [k for k in range(len(sources)) for _ in range(workers)]
    t0 = time.perf_counter()
    if workers <= 1:
        parts = []
        for job in jobs:
            parts.append(_examples_job(job))
            progress(f"  {job[0]} {job[1]}: {len(parts[-1].y)} examples ({time.perf_counter() - t0:.0f} s)")
    else:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            parts = []
            for job, ex in zip(jobs, pool.imap(_examples_job, jobs)):
                parts.append(ex)
                progress(f"  {job[0]} {job[1]} part {job[5] + 1}/{workers}: {len(ex.y)} examples "
                         f"({time.perf_counter() - t0:.0f} s)")
            pool.close()
            pool.join()
    counts = Counter()
    for p in parts:
        counts.update(p.counts)
    offset = 1 + max(src[2] for src in sources)  # scenario i of source k -> group k * offset + i
    return Examples(np.concatenate([p.X for p in parts]), np.concatenate([p.y for p in parts]),
                    np.concatenate([p.groups + k * offset for p, k in zip(parts, source_of)]), counts)


def threshold_table(model: TreeVerdict | VerdictModel, seeds: Sequence[int], n: int, encoder: FragmentEncoder,
                    data=None, thresholds: Sequence[float] = THRESHOLDS,  # noqa: ANN001 - data: a Path
                    workers: int = 1, model_ref: str | None = None,
                    progress: Callable[[str], None] = print) -> list[dict]:
    """The merge figures of ``model`` at each of ``thresholds`` on ``n`` ScanNet layouts validation
    scenarios of every seed in ``seeds`` (scenarios and registration seeded as ``evaluate --task
    merge --seed S`` does), one row per threshold: precision and recall over the node pairs of all
    seeds together, the false merges of every seed's mixed map summed, and each seed's own figures
    (``seeds``). ``model.min_verified`` applies throughout. With ``workers`` > 1 and several seeds,
    the seeds run in that many processes, which load the encoder from ``model_ref`` (a reference
    ``load_matcher`` takes: a weights path, 'shipped')."""
    if workers <= 1 or len(seeds) == 1 or model_ref is None:
        per_seed = [_threshold_job((seed, n, data, model, tuple(thresholds), encoder), progress) for seed in seeds]
    else:
        import multiprocessing

        jobs = [(seed, n, data, model, tuple(thresholds), model_ref) for seed in seeds]  # workers print progress
        with multiprocessing.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
            per_seed = pool.map(_threshold_job, jobs)
            pool.close()
            pool.join()
    table = []
    for k, t in enumerate(thresholds):
        rows = [rows_of_seed[k] for rows_of_seed in per_seed]
        predicted, true, correct = (sum(r[key] for r in rows) for key in ("predicted", "true", "correct"))
        row = {"threshold": t, "precision": correct / predicted if predicted else None,
               "recall": correct / true if true else None,
               "false_merges_mixed_map": sum(r["false_merges_mixed_map"] for r in rows),
               "seeds": rows}
        table.append(row)
        progress(f"  threshold {t:.2f}: merge precision {_figure(row['precision'])} recall {_figure(row['recall'])}, "
                 f"false merges in the mixed map{'s' if len(rows) > 1 else ''} {row['false_merges_mixed_map']}"
                 + (" (seeds: " + ", ".join(f"{r['seed']}: {_figure(r['precision'])} / {_figure(r['recall'])} / "
                                           f"{r['false_merges_mixed_map']}" for r in rows) + ")" if len(rows) > 1 else ""))
    return table


def _threshold_job(job: tuple, progress: Callable[[str], None] | None = None) -> list[dict]:
    """One validation seed's rows of :func:`threshold_table`: (seed, n, data, model, thresholds, encoder or
    the model reference a worker process loads it from); ``progress`` (default: print, flushed) after each
    threshold."""
    from sgalign_server import evaluate as E
    from sgalign_server.data.protocol import set_seed
    from sgalign_server.evaluate_merge import evaluate_scenarios, merge_config

    seed, n, data, model, thresholds, encoder = job
    set_seed(seed)  # as evaluate --task merge --seed does
    if isinstance(encoder, str):
        from sgalign_server.process_tuning import keep_freed_memory, one_blas_thread

        keep_freed_memory()
        one_blas_thread()
        encoder = E.load_matcher(encoder)
    scenarios = merge_scenarios("scannet-layouts", "validation", n, seed, data)
    encoded = _Encoded(encoder)  # the scenarios are encoded once for every threshold
    say = progress or (lambda m: print(m, flush=True))
    rows, t0 = [], time.perf_counter()
    for t in thresholds:
        r = evaluate_scenarios(scenarios, encoded, merge_config(model.with_threshold(t), seed))
        rows.append({"seed": seed, "precision": r["merge_precision"], "recall": r["merge_recall"],
                     **r["merge_pairs"], "false_merges_mixed_map": r["mixed_map"]["false_merges_across_scans"]})
        say(f"  validation seed {seed}, threshold {t:.2f}: {len(scenarios)} scenarios merged "
            f"({time.perf_counter() - t0:.0f} s)")
    return rows


def choose_threshold(table: Sequence[dict], min_precision: float = 0.99) -> float:
    """The threshold of :func:`threshold_table`'s rows by the rule of the module doc: the highest
    recall (then the higher threshold) among rows with precision >= ``min_precision`` and no false
    merge in any mixed map; the highest precision (then recall) when no row qualifies."""
    if not table:
        raise ValueError("no thresholds to choose from")
    # precision is None where a threshold links no pair at all
    ok = [r for r in table if (r["precision"] or 0.0) >= min_precision and r["false_merges_mixed_map"] == 0]
    best = (max(ok, key=lambda r: (r["recall"], r["threshold"])) if ok
            else max(table, key=lambda r: (r["precision"] or 0.0, r["recall"] or 0.0)))
    return float(best["threshold"])


def _figure(value: float | None) -> str:
    return "-" if value is None else f"{value:.4f}"
