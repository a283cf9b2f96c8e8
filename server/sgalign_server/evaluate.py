"""The alignment benchmark behind ``sgalign-server evaluate`` (issue 2, section 7).

One run: load scans (or prepared pairs), cut them into source/reference pairs with the sub-scan
protocol, keep the requested modalities, encode every fragment with one
:class:`~sgalign_server.encoding.FragmentEncoder`, and score node matching (SGAligner and SG-PGM
conventions), the overlap check (alignment score) and registration (box-aware RANSAC + ICP over top-k
candidates; see :func:`sgalign_server.matching.verify.verify_pair`).

Default modalities per dataset (the best documented configuration; what the data lacks is
derived, and the result records given vs derived):

* ``synthetic``: P, M, S, T, R, all given by the generator.
* ``scannet-layouts``: S (boxes given, structure edges derived), T and R derived.
* ``scannet-points``: P, S (edges derived), T (real sentences where they exist, else derived);
  R only from real text (ScanRefer/Nr3D) when ``--text`` finds any for the scans.
* ``3rscan-pair``: P, S (edges derived), T and R derived.
* ``pairs``: whatever the prepared files carry.

For ``scannet-layouts`` the scans used are the held-out ``validation`` split of
:mod:`sgalign_server.data.splits` by default (``split="all"`` takes every file in the folder).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from sgalign_client.fragment import MODALITIES, Fragment
from sgalign_client.modalities import parse_modalities
from sgalign_server.data.pairs import ScenePair
from sgalign_server.encoding import FragmentEncoder, calibrated_threshold, merge_verdict
from sgalign_server.matching import metrics as M
from sgalign_server.matching.baseline import BaselineEncoder, node_positions
from sgalign_server.matching.registration import RegistrationConfig
from sgalign_server.matching.similarity import cosine_similarity
from sgalign_server.matching.verify import VerifyConfig, evidence_verdict, verify_pair

#: The paper's overlap threshold on the alignment score, used when a model carries no calibrated one.
DEFAULT_THRESHOLD = 0.5

DATASETS = ("synthetic", "scannet-layouts", "scannet-points", "3rscan-pair", "pairs")
DERIVABLE = frozenset({"S", "T", "R"})
DEFAULT_MODALITIES = {
    "synthetic": "PMSTR", "scannet-layouts": "STR", "scannet-points": "PST", "3rscan-pair": "PSTR", "pairs": "",
}
REPO = Path(__file__).resolve().parents[2]


def data_root() -> Path:
    """``$SGALIGN_DATA``, else ``../shared/data`` next to the repository."""
    return Path(os.environ.get("SGALIGN_DATA", REPO.parent / "shared" / "data"))


@dataclass(frozen=True)
class EvalOptions:
    """What one evaluation run does; mirrors the CLI flags."""

    dataset: str
    data: Path | None = None
    ref_data: Path | None = None
    layouts: Path | None = None  # scannet-points: folder of layout JSONs to join
    text: tuple[Path, ...] = ()  # scannet-points: ScanRefer JSON and/or Nr3D CSV
    n_pairs: int = 100
    seed: int = 0
    transform: str = "random"
    modalities: str | None = None
    ref_modalities: str | None = None
    model: str | None = None  # None/"shipped" -> the shipped SGAligner++; "baseline"; or a weights path
    threshold: float | None = None  # None: the model's calibrated threshold (checkpoint meta), else 0.5
    split: str = "validation"  # scannet-layouts scans: train, validation, test or all
    task: str = "match"
    points: int | None = None  # P points per object fed to the PointNet (default: the model's, 512)
    merge_verdict: str = "model"  # merge task: "model" (the model's learned verdict when it has one) or "evidence"


@dataclass
class PairSet:
    """Pairs ready for scoring, with what the data gave and what was derived."""

    pairs: list[ScenePair]
    given: frozenset[str]
    derived: frozenset[str]
    info: dict = field(default_factory=dict)


# -- loading ------------------------------------------------------------------------------------
def _letters(modalities: frozenset[str] | set[str]) -> list[str]:
    return [m for m in MODALITIES if m in modalities]


def _present(fragments: Sequence[Fragment]) -> frozenset[str]:
    out: set[str] = set()
    for f in fragments:
        out |= f.modalities
    return frozenset(out)


def _to_derive(requested: frozenset[str], scans: Sequence[Fragment], dataset: str,
               real_only: frozenset[str] = frozenset()) -> tuple[str, ...]:
    """Derivable letters the scans do not carry on every node (S: structure edges, when the scans
    have none); the derivers fill only what is missing. ``real_only`` letters are never derived."""
    given = _present(scans)
    missing = sorted(requested - given - DERIVABLE)
    if missing:
        raise ValueError(f"--modalities: {','.join(missing)} not in the {dataset} data "
                         f"(it carries {','.join(_letters(given)) or 'none'}; derivable: S,T,R)")
    nodes = [n for f in scans for n in f.nodes]
    lacking = {"S": not any(f.edges for f in scans), "T": any(n.caption is None for n in nodes),
               "R": any(not n.referrals for n in nodes)}
    return tuple(m for m in _letters(requested & DERIVABLE - real_only) if lacking[m])


def _sorted_files(folder: Path, suffix: str) -> list[Path]:
    if not folder.is_dir():
        raise FileNotFoundError(f"--data: {folder} is not a folder")
    files = sorted(p for p in folder.iterdir() if p.suffix == suffix)
    if not files:
        raise FileNotFoundError(f"--data: no *{suffix} file in {folder}")
    return files


def _load_layout_scans(folder: Path, split: str) -> tuple[list[Fragment], list[str]]:
    from sgalign_client.io.scannet import load_scannet_layout
    from sgalign_server.data import splits

    files = _sorted_files(folder, ".json")
    by_id = {p.stem: p for p in files}
    ids = sorted(by_id) if split == "all" else splits.select(sorted(by_id), split)
    if not ids:
        raise ValueError(f"--split: no {split} scan among the {len(files)} layouts in {folder}")
    return [load_scannet_layout(by_id[s]) for s in ids], ids


def _load_text(paths: Sequence[Path]):
    from sgalign_client.io.scannet_text import load_scannet_text

    refer = next((p for p in paths if p.suffix == ".json"), None)
    nr3d = next((p for p in paths if p.suffix == ".csv"), None)
    return load_scannet_text(refer, nr3d) if (refer or nr3d) else None


def _generated(scans: list[Fragment], opts: EvalOptions, requested: frozenset[str], text=None,
               real_only: frozenset[str] = frozenset()) -> PairSet:
    from sgalign_server.data.protocol import make_pairs

    derive = _to_derive(requested, scans, opts.dataset, real_only)
    negatives = len(scans) > 1
    pairs = make_pairs(scans, opts.n_pairs, opts.seed, negatives=negatives, transform=opts.transform, text=text)
    pairs = _derive_pairs(pairs, derive, np.random.default_rng(opts.seed))
    info = {"scans": len(scans), "negatives": negatives}
    return PairSet(pairs, _present(scans), frozenset().union(*(p.derived for p in pairs)) if pairs else frozenset(),
                   info)


def _safe_derive(fragment: Fragment, letters: Sequence[str], rng: np.random.Generator) -> Fragment:
    """``derive_fragment``, except that a sub-scan of at most 3 nodes gets its structure edges with
    ``k_nearest = nodes - 1``: ``derive_structure_edges``' default (3 nearest) pairs a node with
    itself in so small a fragment (a self-loop the domain model refuses). Local adapter until the
    deriver guards it."""
    from sgalign_server.data import derive as d
    from sgalign_server.data.protocol import derive_fragment

    if "S" in letters and not fragment.edges and 1 < len(fragment.nodes) <= 3:
        fragment = d.derive_structure_edges(fragment, k_nearest=len(fragment.nodes) - 1)
    return derive_fragment(fragment, letters, rng)


def _derived_of(fragment: Fragment) -> frozenset[str]:
    return frozenset(v.strip() for v in fragment.attributes.get("derived", "").split(",") if v.strip())


def _derive_pairs(pairs: Sequence[ScenePair], letters: Sequence[str], rng: np.random.Generator) -> list[ScenePair]:
    """Derive ``letters`` on each sub-scan after cropping (what each robot sees), like ``make_pairs(derive=...)``."""
    if not letters:
        return list(pairs)
    out = []
    for p in pairs:
        src, ref = _safe_derive(p.source, letters, rng), _safe_derive(p.reference, letters, rng)
        out.append(ScenePair(src, ref, p.correspondences, p.overlap, p.T_ref_from_src, p.scan_id,
                             p.derived | _derived_of(src) | _derived_of(ref), p.meta))
    return out


def _three_rscan_pairs(opts: EvalOptions, requested: frozenset[str]) -> PairSet:
    """Two sub-scans of one scan in one frame; the random transform goes on B, once per seed."""
    from sgalign_client import geometry
    from sgalign_client.io.rscan import load_3rscan_points
    from sgalign_server.data.protocol import sample_transform

    if opts.data is None or opts.ref_data is None:
        raise ValueError("--dataset 3rscan-pair needs --data A.npy and --ref-data B.npy")
    a, b = load_3rscan_points(opts.data), load_3rscan_points(opts.ref_data)
    derive = _to_derive(requested, [a, b], opts.dataset)
    rng = np.random.default_rng(opts.seed)
    if derive:
        a, b = _safe_derive(a, derive, rng), _safe_derive(b, derive, rng)
    shared = tuple((i, i) for i in sorted(set(a.node_ids) & set(b.node_ids)))
    pairs = []
    for k in range(opts.n_pairs):
        T = sample_transform(rng, opts.transform)
        pairs.append(ScenePair(source=a, reference=geometry.transform_fragment(T, b), correspondences=shared,
                               overlap=bool(shared), T_ref_from_src=T, scan_id=a.attributes.get("scan_id", ""),
                               derived=frozenset(derive), meta={"repeat": k}))
    return PairSet(pairs, _present([a, b]), frozenset(derive), {"scans": 1, "negatives": False})


def load_pair_set(opts: EvalOptions) -> PairSet:
    """The pairs of ``opts.dataset`` with their modalities restricted to the request."""
    if opts.dataset not in DATASETS:
        raise ValueError(f"--dataset: unknown {opts.dataset!r}; choose from {', '.join(DATASETS)}")
    root = data_root()
    default = opts.modalities is None
    requested = parse_modalities(opts.modalities) if opts.modalities else (
        parse_modalities(DEFAULT_MODALITIES[opts.dataset]) if DEFAULT_MODALITIES[opts.dataset] else None)
    if opts.dataset == "synthetic":
        from sgalign_server.data.synthetic import generate_scenes

        n_scenes = max(4, min(opts.n_pairs, 100))
        ps = _generated(generate_scenes(n_scenes, opts.seed), opts, requested)
    elif opts.dataset == "scannet-layouts":
        folder = opts.data or root / "scannet-layouts" / "train"
        scans, ids = _load_layout_scans(folder, opts.split)
        if opts.ref_data is not None:
            from sgalign_server.data.predicted import make_predicted_pairs

            pred, _ = _load_layout_scans(opts.ref_data, "all")
            pred = [p for p in pred if p.attributes.get("scan_id") in set(ids)]
            pairs = make_predicted_pairs(scans, pred, opts.n_pairs, opts.seed, transform=opts.transform)
            pairs = _derive_pairs(pairs, _to_derive(requested, scans, opts.dataset), np.random.default_rng(opts.seed))
            ps = PairSet(pairs, _present(scans), frozenset().union(*(p.derived for p in pairs)) if pairs else frozenset(),
                         {"scans": len(scans), "mode": "predicted-vs-ground-truth"})
        else:
            ps = _generated(scans, opts, requested)
        ps.info.update({"folder": str(folder), "split": opts.split, "scan_ids_first": ids[:5]})
    elif opts.dataset == "scannet-points":
        from sgalign_client.io.scannet import load_scannet_points

        folder = opts.data or root / "scannet-scene0000"
        layouts = opts.layouts or root / "scannet-layouts" / "train"
        text = _load_text(opts.text) if opts.text else None
        scans = []
        for npz in _sorted_files(folder, ".npz"):
            layout = layouts / f"{npz.stem}.json"
            scans.append(load_scannet_points(npz, layout if layout.exists() else None, text))
        real_only: frozenset[str] = frozenset()
        if default and text is not None and any(n.referrals for s in scans for n in s.nodes):
            requested, real_only = requested | {"R"}, frozenset({"R"})  # R only from the real sentences
        ps = _generated(scans, opts, requested, text=None, real_only=real_only)
        ps.info.update({"folder": str(folder), "text": [str(p) for p in opts.text]})
    elif opts.dataset == "3rscan-pair":
        ps = _three_rscan_pairs(opts, requested)
    else:
        from sgalign_server.data.pairs_dir import load_pairs_dir

        folder = opts.data or Path(".")
        pairs = load_pairs_dir(folder)
        derived = frozenset().union(*(p.derived for p in pairs)) if pairs else frozenset()
        present = _present([f for p in pairs for f in (p.source, p.reference)])
        ps = PairSet(pairs, present - derived, derived, {"folder": str(folder)})
        if requested is None:
            requested = present
    ref_requested = parse_modalities(opts.ref_modalities) if opts.ref_modalities else requested
    return _restrict(ps, requested, ref_requested, opts.dataset)


def _restrict(ps: PairSet, src_mods: frozenset[str], ref_mods: frozenset[str], dataset: str) -> PairSet:
    """Keep only the requested modalities on each side; a requested one that no fragment carries is an error."""
    for flag, mods, side in (("--modalities", src_mods, "source"), ("--ref-modalities", ref_mods, "reference")):
        have = _present([getattr(p, side) for p in ps.pairs])
        missing = _letters(mods - have)
        if missing:
            raise ValueError(f"{flag}: {','.join(missing)} absent from every {side} fragment of the {dataset} "
                             f"data (it carries {','.join(_letters(have)) or 'none'})")
    out = []
    for p in ps.pairs:
        src, ref = p.source.with_modalities(src_mods), p.reference.with_modalities(ref_mods)
        si, ri = set(src.node_ids), set(ref.node_ids)
        corr = tuple(c for c in p.correspondences if c[0] in si and c[1] in ri)
        out.append(ScenePair(src, ref, corr, p.overlap, p.T_ref_from_src, p.scan_id, p.derived, p.meta))
    ps.info.update({"modalities": "".join(_letters(src_mods)), "ref_modalities": "".join(_letters(ref_mods))})
    return PairSet(out, ps.given, ps.derived, ps.info)


def load_matcher(model: str | None) -> FragmentEncoder:
    """``"baseline"``: the non-learned :class:`BaselineEncoder`; None, ``""`` or ``"shipped"``: the
    SGAligner++ weights shipped in the package; anything else: a weights path for
    ``sgalign_server.model.encoder.load_encoder``."""
    if model == "baseline":
        return BaselineEncoder()
    if model in (None, ""):
        model = "shipped"
    try:
        from sgalign_server.model.encoder import load_encoder
    except ImportError as e:
        raise RuntimeError(f"--model {model}: the learned encoder is not available ({e})") from None
    return load_encoder(None if model == "shipped" else model)


def model_threshold(encoder: FragmentEncoder) -> float:
    """The overlap threshold calibrated for ``encoder``, or the paper's 0.5."""
    value = calibrated_threshold(encoder)
    return value if value is not None else DEFAULT_THRESHOLD


# -- scoring -------------------------------------------------------------------------------------
def _encode_all(encoder: FragmentEncoder, fragments: list[Fragment], batch: int = 64) -> tuple[list[np.ndarray], float]:
    out: list[np.ndarray] = []
    t0 = time.perf_counter()
    for i in range(0, len(fragments), batch):
        out.extend(encoder.encode_many(fragments[i:i + batch]))
    return out, time.perf_counter() - t0


def score_pairs(pairs: Sequence[ScenePair], encoder: FragmentEncoder, *, threshold: float = DEFAULT_THRESHOLD,
                registration: RegistrationConfig = RegistrationConfig(), verdict=None) -> dict:  # noqa: ANN001
    """Every figure of the benchmark for ``pairs`` encoded by ``encoder`` (a JSON-ready dict).
    ``verdict``: the learned verdict the service's overlap question takes (``merge_verdict``), or
    None for the evidence rules; the rules' figures are reported beside it either way."""
    frags = [f for p in pairs for f in (p.source, p.reference)]
    embs, encode_s = _encode_all(encoder, frags)
    sg_ranks, pgm, scores, labels, reg_errors, per_pair, verdicts, checks = [], [], [], [], [], [], [], []
    rules = []
    rules_config = VerifyConfig(registration=registration, skip_registration_below_score=False)
    verify_config = dataclasses.replace(rules_config, verdict=verdict)
    t_reg = 0.0
    for k, p in enumerate(pairs):
        es, er = embs[2 * k], embs[2 * k + 1]
        si = {n: i for i, n in enumerate(p.source.node_ids)}
        ri = {n: i for i, n in enumerate(p.reference.node_ids)}
        anchors = np.array([(si[a], ri[b]) for a, b in p.correspondences if a in si and b in ri],
                           dtype=np.int64).reshape(-1, 2)
        r1, r2 = M.sgaligner_ranks(es, er, anchors), M.pgm_ranks(es, er, anchors)
        sg_ranks.append(r1)
        pgm.append(r2)
        a = M.alignment_score(es, er)
        scores.append(a)
        labels.append(bool(p.overlap))
        row = {"scan_id": p.scan_id, "overlap": bool(p.overlap), "n_source": len(si), "n_reference": len(ri),
               "n_anchors": int(len(anchors)), "alignment_score": round(a, 4),
               "mrr": round(float(np.mean(1.0 / r1)), 4) if len(r1) else None}
        # The service's verdict (issue 5): the alignment score AND a geometric verification that
        # the matches can be put into one frame; run on every pair, positives and negatives alike.
        # The registration is what AlignFragments returns: made below the verdict's score gate too.
        t0 = time.perf_counter()
        check = verify_pair(p.source, p.reference, cosine_similarity(es, er), verify_config,
                            src_embeddings=es, ref_embeddings=er)
        t_reg += time.perf_counter() - t0
        answer = bool(check.overlaps) and a >= threshold  # what ScoreOverlap answers
        verdicts.append(answer)
        checks.append(bool(check.overlaps))
        rules.append(evidence_verdict(check, rules_config) and a >= threshold)  # the rules, same registration
        row["verified_overlap"] = answer
        if p.overlap and p.T_ref_from_src is not None and len(anchors):
            src_pos, _ = node_positions(p.source)
            gt_pts = src_pos[anchors[:, 0]]
            gt_pts = gt_pts[np.isfinite(gt_pts).all(axis=1)]
            err = None if check.registration is None else M.registration_error(
                check.registration.T, p.T_ref_from_src, gt_pts)
            reg_errors.append(err)
            row["registration_rmse"] = None if err is None or not math.isfinite(err.rmse) else round(err.rmse, 4)
        per_pair.append(row)
    pooled, per = M.pooled_rank_metrics(sg_ranks), M.per_pair_rank_metrics(pgm)
    ov = M.overlap_metrics(scores, labels, threshold)
    best = M.best_threshold(scores, labels)
    reg = M.summarise_registration(reg_errors)
    # verdicts are 0/1 scores: at threshold 0.5 the metrics count them as they are
    vov = M.overlap_metrics([float(v) for v in verdicts], labels, 0.5)
    rov = M.overlap_metrics([float(v) for v in rules], labels, 0.5)
    vbest = M.best_threshold(scores, labels, gate=checks)  # the service's verdict at its best threshold here
    n_frag = max(len(frags), 1)
    return {
        "pairs": len(pairs),
        "positive_pairs": int(sum(labels)),
        "negative_pairs": int(len(labels) - sum(labels)),
        "anchors": pooled.n,
        "mrr": _num(pooled.mrr), "hits@1": _num(pooled.hits[1]), "hits@3": _num(pooled.hits[3]),
        "hits@5": _num(pooled.hits[5]),
        "pgm_mrr": _num(per.mrr), "pgm_hits@1": _num(per.hits[1]), "pgm_hits@3": _num(per.hits[3]),
        "pgm_hits@5": _num(per.hits[5]),
        "overlap": {"threshold": ov.threshold, "precision": ov.precision, "recall": ov.recall, "f1": ov.f1,
                    "auc": ov.auc, "positives": ov.n_positive, "negatives": ov.n_negative,
                    # what the best threshold on THIS data would give (for calibration on validation only)
                    "best_threshold_here": best.threshold, "best_f1_here": best.f1},
        "overlap_verified": {"threshold": threshold, "precision": vov.precision, "recall": vov.recall, "f1": vov.f1,
                             "best_threshold_here": vbest.threshold, "best_f1_here": vbest.f1,
                             "verdict": "evidence rules" if verdict is None else "learned"},
        "overlap_verified_evidence_rules": {"precision": rov.precision, "recall": rov.recall, "f1": rov.f1},
        "registration": None if reg is None else {
            "success_rate": reg.success_rate, "median_rre_deg": reg.median_rre_deg,
            "median_rte_m": reg.median_rte_m, "median_rmse_m": reg.median_rmse_m, "pairs": reg.n,
            "estimated": reg.n_estimated, "mode": registration.mode,
            "success_rmse_m": M.REGISTRATION_SUCCESS_RMSE_M},
        "encode_ms_per_fragment": 1000.0 * encode_s / n_frag,
        "verify_ms_per_pair": 1000.0 * t_reg / max(len(pairs), 1),
        "per_pair": per_pair,
    }


def _num(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def run_evaluation(opts: EvalOptions, command: str = "") -> dict:
    """Load, encode, score; the dict is what ``--json`` writes."""
    if opts.task not in ("match", "merge"):
        raise ValueError(f"--task: unknown {opts.task!r}; choose from match, merge")
    if opts.n_pairs < 1:
        raise ValueError(f"--pairs: must be >= 1, got {opts.n_pairs}")
    if opts.task == "merge":
        from sgalign_server.evaluate_merge import run_merge_evaluation

        return run_merge_evaluation(opts, command)
    from sgalign_server.data.protocol import set_seed

    set_seed(opts.seed)
    t0 = time.perf_counter()
    encoder = load_matcher(opts.model)
    if opts.points is not None:
        if opts.points < 1:
            raise ValueError(f"--points: must be >= 1, got {opts.points}")
        if not hasattr(encoder, "p_points"):
            raise ValueError(f"--points: the {encoder.name} matcher has no point-resolution setting")
        encoder.p_points = int(opts.points)
    threshold = model_threshold(encoder) if opts.threshold is None else float(opts.threshold)
    ps = load_pair_set(opts)
    t_load = time.perf_counter() - t0
    mode = "se3" if opts.transform == "so3" else "yaw"
    result = score_pairs(ps.pairs, encoder, threshold=threshold,
                         registration=RegistrationConfig(mode=mode, seed=opts.seed), verdict=merge_verdict(encoder))
    head = {
        "dataset": opts.dataset,
        "task": opts.task,
        "modalities": {"source": ps.info.get("modalities"), "reference": ps.info.get("ref_modalities"),
                       "given": "".join(_letters(ps.given)), "derived": "".join(_letters(ps.derived))},
        "model": {"name": encoder.name, "version": encoder.version},
        "points_per_object": getattr(encoder, "p_points", None),
        "seed": opts.seed,
        "transform": opts.transform,
        "data": ps.info,
        "command": command,
    }
    result = {**head, **result}
    result["seconds"] = {"load_and_pairs": round(t_load, 3), "total": round(time.perf_counter() - t0, 3)}
    return result
