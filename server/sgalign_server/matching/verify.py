"""Geometric verification of two fragments: candidate matches -> transform -> verified matches.

The overlap verdict that merging relies on (issue 5, "Registration and verification"): two
fragments overlap when their embeddings agree (the alignment score) AND a rigid transform puts at
least ``min_verified`` matched objects on top of each other, with enough distinctive evidence
(look-alike candidates count fractionally); two rooms that look alike but cannot be put into one
frame are therefore not merged. Two checks of the transform can follow: the boxes it overlays
must be alike (:func:`overlay_conflicts`), and for a weak pair what it puts inside the other
fragment's extent must be there (:func:`unseen_boxes`).

Two verdicts use this: the overlap question (``ScoreOverlap``, ``evaluate``'s overlap check; its
threshold calibrated on validation with it) takes :class:`VerifyConfig`'s defaults, with both
checks off; a merge link (:data:`MERGE_VERIFY`, the default of ``MergeConfig.verify``) needs more
evidence and both checks, since one false link merges two places. ``MERGE_VERIFY``'s
``min_evidence``, ``max_conflict_share`` and ``max_unseen_share`` were chosen on the merge scenarios
of ScanNet layouts validation and synthetic (docs/RESULTS.md, section 7). A learned verdict
(:mod:`sgalign_server.matching.verdict`, fitted per encoder by ``sgalign-server fit-verdict``) can
take the place of those three thresholds (``VerifyConfig.verdict``); the server and ``evaluate
--task merge`` use the one the model's checkpoint carries.

Candidates are each source node's ``top_k`` most similar reference nodes (not only the mutual
nearest neighbours, so a node whose best match is a look-alike still contributes its true
partner), registered by :func:`~sgalign_server.matching.box_registration.register_boxes`. Once
the transform is known, the verified matches are the one-to-one assignment (Hungarian, by
similarity) among all node pairs that the transform puts together and whose similarity reaches
``min_similarity``: geometry finds partners the embedding ranked low.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from sgalign_client.fragment import Fragment
from sgalign_server.matching.box_registration import (
    NodeGeometry, box_overlap, face_residuals, node_geometry, register_boxes,
)
from sgalign_server.matching.metrics import alignment_score
from sgalign_server.matching.registration import Registration, RegistrationConfig, register_matches
from sgalign_server.matching.similarity import Match, top_k_matches
from sgalign_server.matching.verdict import TreeVerdict, VerdictModel, verdict_features


@dataclass(frozen=True)
class VerifyConfig:
    """Knobs of :func:`verify_pair`."""

    top_k: int = 3  # candidates per source node handed to RANSAC
    min_candidate_similarity: float = 0.0  # candidates below this are not tried
    min_similarity: float = 0.6  # a verified match needs at least this similarity (the geometry-found ones too)
    temperature: float = 0.05  # of the dual softmax that weighs candidates by how distinctive they are
    min_verified: int = 3  # verified matches needed to call the pair overlapping
    min_evidence: float = 2.0  # summed dual-softmax weight of the verified matches needed as well
    min_alignment_score: float = 0.4  # embedding alignment score needed too (when embeddings are given)
    # Below that score the verdict is no whatever the geometry says, so the registration is skipped
    # (the merge and the overlap summary verify many such candidates); False registers anyway and
    # reports the transform and its verified matches, the verdict still no (``evaluate``'s
    # registration, which measures what ``AlignFragments`` returns: a verification without
    # embeddings, as ``Maps.align`` makes, has no score gate at all).
    skip_registration_below_score: bool = True
    # ... in the source-to-reference direction only (SGAligner's score, normalised by the reference's
    # nodes), or with ``symmetric_score`` the larger of the two directions, so a small fragment
    # whose every object is in a big one is not refused for the big one's size.
    symmetric_score: bool = False
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    # Overlay check: under the transform, a source box that overlaps reference boxes (intersection
    # over the smaller >= conflict_overlap) of which none is alike (similarity >= conflict_similarity
    # and one label, or >= conflict_label_free) is a conflict; the pair is refused when conflicts
    # are at least max_conflict_share of the overlapping source boxes. 1.0 turns the check off.
    conflict_overlap: float = 0.3
    conflict_similarity: float = 0.7
    conflict_label_free: float = 0.8
    max_conflict_share: float = 1.0
    # Free-space check of weak pairs (at most weak_verified verified matches): the boxes that the
    # transform puts well inside the other fragment's extent (its boxes' footprint shrunk by
    # unseen_margin) yet onto none of its boxes are unseen there; the pair is refused when they
    # are at least max_unseen_share of those put inside (both directions pooled). 1.0: off.
    weak_verified: int = 4
    unseen_margin: float = 0.3
    max_unseen_share: float = 1.0
    # A learned verdict (matching/verdict.py) in place of min_verified, min_evidence and the two
    # checks' shares: its own min_verified and min_alignment_score apply; it needs the embeddings
    # (without them the rules above decide).
    verdict: TreeVerdict | VerdictModel | None = None


#: The verification a merge link needs (``MergeConfig.verify``): more evidence, and both checks.
MERGE_VERIFY = VerifyConfig(min_evidence=2.75, max_conflict_share=0.4, max_unseen_share=0.45, symmetric_score=True)


@dataclass(frozen=True)
class Verification:
    """The outcome of :func:`verify_pair`.

    ``verified`` are one-to-one matches (sorted by source index) consistent with ``registration``
    (empty when it is None); ``evidence`` their summed dual-softmax weight (how many of them are
    distinctive: look-alikes count fractionally); ``alignment_score`` NaN without embeddings;
    ``overlaps`` is the verdict.
    """

    candidates: tuple[Match, ...]
    verified: tuple[Match, ...]
    registration: Registration | None
    alignment_score: float
    evidence: float
    overlaps: bool
    overlay: tuple[int, int] = (0, 0)  # (alike, conflicting) overlapping source boxes (:func:`overlay_conflicts`)


def dual_softmax(sim: np.ndarray, temperature: float) -> np.ndarray:
    """float64 (Ns, Nr) row softmax times column softmax of ``sim / temperature``: high only for a
    pair that is each node's clear favourite, so look-alikes (several chairs, four walls) share
    their weight instead of each voting at full strength."""
    z = np.asarray(sim, dtype=np.float64) / temperature
    row = np.exp(z - z.max(axis=1, keepdims=True))
    col = np.exp(z - z.max(axis=0, keepdims=True))
    return (row / row.sum(axis=1, keepdims=True)) * (col / col.sum(axis=0, keepdims=True))


def verified_assignment(T: np.ndarray, src: NodeGeometry, ref: NodeGeometry, sim: np.ndarray,
                        threshold: float, min_similarity: float) -> list[Match]:
    """One-to-one matches (maximum total similarity) among the node pairs whose face residual
    under ``T`` (4, 4) is below ``threshold`` and whose similarity is at least ``min_similarity``."""
    alike = (sim >= min_similarity) & src.placed[:, None] & ref.placed[None, :]
    pairs = np.argwhere(alike)  # (source, reference), row-major (the residuals never need the others)
    if not len(pairs):
        return []
    res, _, _ = face_residuals(T[None, :3, :3], T[None, :3, 3], src, ref, pairs, long_slack=False)
    ok = res[0] < threshold
    if not ok.any():
        return []
    gain = np.zeros(sim.shape)
    gain[pairs[ok, 0], pairs[ok, 1]] = 1.0 + sim[pairs[ok, 0], pairs[ok, 1]]  # > 0 exactly on allowed pairs
    rows, cols = linear_sum_assignment(gain, maximize=True)
    return [Match(int(i), int(j), float(sim[i, j])) for i, j in zip(rows, cols) if gain[i, j] > 0]


@dataclass(frozen=True)
class AssociationConfig:
    """Knobs of :func:`geometric_assignment` (node association once two fragments share a frame)."""

    min_overlap: float = 0.3  # box intersection over the smaller box a pair of boxed nodes needs
    max_distance: float = 0.2  # metres between centres for nodes without a box on either side
    min_similarity: float = 0.7  # embedding similarity every associated pair needs (overlapping look-alikes)
    label_free_similarity: float = 0.8  # ... and this much when the labels differ or are missing
    #: The verified (preferred) pairs of two boxed nodes must overlap like every other pair
    #: (``min_overlap``): the registration verifies a box match by its faces, and two walls meeting
    #: at a corner share faces there while their boxes hardly overlap. (Without a box the
    #: registration already verified the centres' distance, and crops move centres: no gate.)
    gate_preferred: bool = True


def _pair_grid(si: np.ndarray, ri: np.ndarray) -> np.ndarray:
    """int64 (len(si) * len(ri), 2): every (source, reference) pair of the two index sets, row-major."""
    return np.stack(np.meshgrid(si, ri, indexing="ij"), axis=-1).reshape(-1, 2)


def _alike(a: np.ndarray, b: np.ndarray, sim: np.ndarray, src_labels: Sequence[str | None],
           ref_labels: Sequence[str | None], min_similarity: float, label_free: float) -> np.ndarray:
    """bool per pair (a[i], b[i]): similarity >= ``min_similarity`` and either one non-empty label
    on both sides or similarity >= ``label_free``."""
    ls = np.array([x or "" for x in src_labels], dtype=object)[a]
    lr = np.array([x or "" for x in ref_labels], dtype=object)[b]
    s_ab = sim[a, b]
    return (s_ab >= min_similarity) & (((ls == lr) & (ls != "")) | (s_ab >= label_free))


def geometric_assignment(T: np.ndarray, src: NodeGeometry, ref: NodeGeometry, sim: np.ndarray,
                         src_labels: Sequence[str | None], ref_labels: Sequence[str | None],
                         config: AssociationConfig = AssociationConfig(),
                         preferred: Sequence[Match] = ()) -> list[Match]:
    """One-to-one node matches of two fragments put into one frame by ``T`` (4, 4) ref-from-src.

    A pair is allowed when its boxes overlap (:func:`box_overlap` >= ``min_overlap``; centres
    within ``max_distance`` when a side has no box) and it is alike: similarity >= ``min_similarity``
    and either one (non-empty) label on both sides or similarity >= ``label_free_similarity``. The
    ``preferred`` matches (the verified ones) need the box overlap only (``gate_preferred``). Among
    the allowed pairs the assignment maximises overlap + similarity (+ 1 for a preferred pair), Hungarian
    (``scipy.optimize.linear_sum_assignment``), so a crop is given to the one object it overlaps
    most and two nodes of one fragment never share a partner."""
    sim = np.asarray(sim, dtype=np.float64)
    ns, nr = sim.shape
    if not ns or not nr:
        return []
    si, ri = np.nonzero(src.placed)[0], np.nonzero(ref.placed)[0]
    gain = np.zeros((ns, nr))
    apart = np.zeros((ns, nr), dtype=bool)  # two boxes that miss the overlap gate
    if len(si) and len(ri):
        pairs = _pair_grid(si, ri)
        a, b = pairs[:, 0], pairs[:, 1]
        boxed = src.has_box[a] & ref.has_box[b]
        over = box_overlap(np.asarray(T, dtype=np.float64), src, ref, pairs)
        dist = np.linalg.norm(src.centres[a] @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3] - ref.centres[b], axis=1)
        near = np.where(boxed, over >= config.min_overlap, dist < config.max_distance)
        apart[a, b] = boxed & (over < config.min_overlap)
        s_ab = sim[a, b]
        ok = near & _alike(a, b, sim, src_labels, ref_labels, config.min_similarity, config.label_free_similarity)
        gain[a[ok], b[ok]] = np.where(boxed[ok], over[ok], 1.0) + s_ab[ok] + 1e-6
    for m in preferred:
        if config.gate_preferred and apart[m.source, m.reference]:
            continue
        gain[m.source, m.reference] = max(gain[m.source, m.reference], 1.0 + sim[m.source, m.reference] + 1e-6) + 1.0
    if not (gain > 0).any():
        return []
    rows, cols = linear_sum_assignment(gain, maximize=True)
    return sorted((Match(int(i), int(j), float(sim[i, j])) for i, j in zip(rows, cols) if gain[i, j] > 0),
                  key=lambda m: m.source)


def evidence_verdict(v: Verification, config: VerifyConfig) -> bool:
    """``config``'s verdict from the evidence of a verification ``v`` made under any config with
    the same registration and candidate knobs (e.g. a merge link's, made with more evidence
    required and both checks on): what :func:`verify_pair` with both checks off would say."""
    return (v.registration is not None and len(v.verified) >= config.min_verified
            and v.evidence >= config.min_evidence and not v.alignment_score < config.min_alignment_score)


def verify_pair(source: Fragment, reference: Fragment, sim: np.ndarray, config: VerifyConfig = VerifyConfig(), *,
                src_embeddings: np.ndarray | None = None, ref_embeddings: np.ndarray | None = None,
                src_geometry: NodeGeometry | None = None, ref_geometry: NodeGeometry | None = None) -> Verification:
    """Register ``source`` onto ``reference`` from the similarity matrix ``sim`` float (Ns, Nr) and
    verify the matches. Embeddings (for the alignment score) and precomputed geometry are optional."""
    sim = np.asarray(sim, dtype=np.float64)
    src = src_geometry or node_geometry(source)
    ref = ref_geometry or node_geometry(reference)
    score = reverse = float("nan")
    if src_embeddings is not None:
        score = alignment_score(src_embeddings, ref_embeddings)
        if config.symmetric_score or config.verdict is not None:
            reverse = alignment_score(ref_embeddings, src_embeddings)
    gate = max(score, reverse) if config.symmetric_score and src_embeddings is not None else score
    src_placed, ref_placed = src.placed, ref.placed
    cands = tuple(m for m in top_k_matches(sim, config.top_k, config.min_candidate_similarity)
                  if src_placed[m.source] and ref_placed[m.reference])
    below = gate < config.min_alignment_score  # cannot overlap (False for a NaN score)
    if not cands or (below and config.skip_registration_below_score):
        return Verification((), (), None, score, 0.0, False)
    pairs = np.array([[m.source, m.reference] for m in cands], dtype=np.int64)
    distinct = dual_softmax(sim, config.temperature)
    weights = distinct[pairs[:, 0], pairs[:, 1]]
    reg_cfg = config.registration
    if reg_cfg.mode == "yaw":
        reg = register_boxes(src, ref, pairs, weights, reg_cfg)
    else:  # full SE(3): centroids only (boxes are gravity-aligned, a tilted frame breaks them)
        reg = register_matches(np.nan_to_num(src.centres), np.nan_to_num(ref.centres), pairs, weights=weights,
                               src_points=src.points, ref_points=ref.points, config=reg_cfg)
    if reg is None:
        return Verification(cands, (), None, score, 0.0, False)
    verified = tuple(verified_assignment(np.asarray(reg.T), src, ref, sim, reg_cfg.inlier_threshold,
                                         config.min_similarity))
    evidence = float(sum(distinct[m.source, m.reference] for m in verified))
    if below:  # registered only to report the transform (skip_registration_below_score off)
        return Verification(cands, verified, reg, score, evidence, False)
    if config.verdict is not None and src_embeddings is not None:
        v = Verification(cands, verified, reg, score, evidence, False)
        x, overlay = verdict_measurements(v, source, reference, src, ref, sim, reverse, config)
        return replace(v, overlaps=config.verdict.accepts(x, len(verified)), overlay=overlay)
    overlaps = (len(verified) >= config.min_verified
                and evidence >= config.min_evidence)  # NaN score (no embeddings): geometry decides
    overlay = (0, 0)
    if overlaps and config.max_conflict_share < 1.0:
        overlay = overlay_conflicts(np.asarray(reg.T), src, ref, sim, [n.label for n in source.nodes],
                                    [n.label for n in reference.nodes], config)
        overlaps = overlay[1] < config.max_conflict_share * sum(overlay)
    if overlaps and config.max_unseen_share < 1.0 and len(verified) <= config.weak_verified:
        T = np.asarray(reg.T)
        inside, unseen = (a + b for a, b in zip(unseen_boxes(T, src, ref, config.unseen_margin),
                                                 unseen_boxes(np.linalg.inv(T), ref, src, config.unseen_margin)))
        overlaps = unseen < config.max_unseen_share * max(inside, 1)
    return Verification(cands, verified, reg, score, evidence, overlaps, overlay)


def verify_posed(source: Fragment, reference: Fragment, sim: np.ndarray, T: np.ndarray,
                 config: VerifyConfig = VerifyConfig(), *, src_embeddings: np.ndarray | None = None,
                 ref_embeddings: np.ndarray | None = None, src_geometry: NodeGeometry | None = None,
                 ref_geometry: NodeGeometry | None = None) -> Verification:
    """Verify a transform known from elsewhere instead of registering: ``T`` (4, 4) reference-from-
    source (the map's poses of two fragments it placed in one component, say). The verified
    matches, the evidence and the verdict are :func:`verify_pair`'s under ``T`` (hand-set rules,
    checks as ``config`` sets them; ``config.verdict`` where it is set and embeddings are given);
    the registration carries ``T`` itself, its inliers are the verified matches (``residuals``
    and ``rmse`` their face residuals) and its confidence is
    :func:`~sgalign_server.matching.box_registration.register_boxes`' over the source nodes that
    have an alike partner. No candidates: no search was made."""
    sim = np.asarray(sim, dtype=np.float64)
    T = np.asarray(T, dtype=np.float64)
    src = src_geometry or node_geometry(source)
    ref = ref_geometry or node_geometry(reference)
    score = float("nan") if src_embeddings is None else alignment_score(src_embeddings, ref_embeddings)
    reg_cfg = config.registration
    verified = tuple(verified_assignment(T, src, ref, sim, reg_cfg.inlier_threshold, config.min_similarity))
    if len(verified) < reg_cfg.min_inliers:
        return Verification((), verified, None, score, 0.0, False)
    pairs = np.array([[m.source, m.reference] for m in verified], dtype=np.int64)
    res, _, _ = face_residuals(T[None, :3, :3], T[None, :3, 3], src, ref, pairs, long_slack=False)
    alike = (sim >= config.min_similarity) & src.placed[:, None] & ref.placed[None, :]
    k, n_src = len(verified), max(int(alike.any(axis=1).sum()), 1)
    T_ro = T.copy()
    inliers, residuals = np.arange(k, dtype=np.int64), np.asarray(res[0], dtype=np.float64).copy()
    for arr in (T_ro, inliers, residuals):
        arr.setflags(write=False)
    reg = Registration(T=T_ro, inliers=inliers, rmse=float(np.sqrt(np.mean(residuals ** 2))), residuals=residuals,
                       confidence=float(min(k / n_src, 1.0) * (1.0 - 2.0 ** -(k - 2))))
    distinct = dual_softmax(sim, config.temperature)
    evidence = float(sum(distinct[m.source, m.reference] for m in verified))
    v = Verification((), verified, reg, score, evidence, False)
    if config.verdict is not None and src_embeddings is not None:  # as verify_pair judges
        reverse = alignment_score(ref_embeddings, src_embeddings)
        x, overlay = verdict_measurements(v, source, reference, src, ref, sim, reverse, config)
        return replace(v, overlaps=config.verdict.accepts(x, len(verified)), overlay=overlay)
    return replace(v, overlaps=evidence_verdict(v, config))


def verdict_measurements(v: Verification, source: Fragment, reference: Fragment, src: NodeGeometry,
                         ref: NodeGeometry, sim: np.ndarray, reverse_score: float,
                         config: VerifyConfig = VerifyConfig()) -> tuple[np.ndarray, tuple[int, int]]:
    """The learned verdict's features of a verification ``v`` with a registration (both checks
    measured under its transform, whatever ``v``'s verdict), and the overlay (alike, conflicting);
    ``reverse_score`` is the alignment score from ``reference`` to ``source``."""
    reg = v.registration
    if reg is None:
        raise ValueError("verdict_measurements: the verification has no registration")
    T = np.asarray(reg.T)
    overlay = overlay_conflicts(T, src, ref, sim, [n.label for n in source.nodes], [n.label for n in reference.nodes],
                                config)
    inside, unseen = (a + b for a, b in zip(unseen_boxes(T, src, ref, config.unseen_margin),
                                             unseen_boxes(np.linalg.inv(T), ref, src, config.unseen_margin)))
    with_points = sum(1 for m in v.verified if src.points[m.source] is not None and len(src.points[m.source])
                      and ref.points[m.reference] is not None and len(ref.points[m.reference]))
    x = verdict_features(verified_similarities=[m.similarity for m in v.verified], evidence=v.evidence,
                         scores=(v.alignment_score, reverse_score), overlay=overlay, inside=inside, unseen=unseen,
                         registration_confidence=reg.confidence, registration_rmse=reg.rmse,
                         inliers=len(reg.inliers), candidates=len(v.candidates),
                         placed=(int(src.placed.sum()), int(ref.placed.sum())),
                         points_share=with_points / max(len(v.verified), 1))
    return x, overlay


def unseen_boxes(T: np.ndarray, src: NodeGeometry, ref: NodeGeometry, margin: float) -> tuple[int, int]:
    """(inside, unseen): the source boxes whose centres ``T`` (4, 4) puts inside the horizontal
    footprint of the reference boxes shrunk by ``margin`` metres, and those of them that overlap
    no reference box at all. Under a right transform most of what one robot saw inside the other's
    extent, the other saw too; two look-alike corners of different rooms agree on the corner only."""
    si, ri = np.nonzero(src.placed & src.has_box)[0], np.nonzero(ref.placed & ref.has_box)[0]
    if not len(si) or not len(ri):
        return 0, 0
    reach = np.hypot(ref.half[ri, 0], ref.half[ri, 1])  # a box's footprint lies within its half diagonal
    lo = (ref.centres[ri, :2] - reach[:, None]).min(axis=0) + margin
    hi = (ref.centres[ri, :2] + reach[:, None]).max(axis=0) - margin
    c = src.centres[si] @ T[:3, :3].T + T[:3, 3]
    ins = si[np.all((c[:, :2] >= lo) & (c[:, :2] <= hi), axis=1)]
    if not len(ins):
        return 0, 0
    pairs = _pair_grid(ins, ri)
    touched = (box_overlap(T, src, ref, pairs) > 0.0).reshape(len(ins), len(ri)).any(axis=1)
    return len(ins), int((~touched).sum())


def overlay_conflicts(T: np.ndarray, src: NodeGeometry, ref: NodeGeometry, sim: np.ndarray,
                      src_labels: Sequence[str | None], ref_labels: Sequence[str | None],
                      config: VerifyConfig = VerifyConfig()) -> tuple[int, int]:
    """(alike, conflicting): the source boxes that ``T`` (4, 4) puts into a reference box alike to
    them, and those it puts only into reference boxes unlike them (see :class:`VerifyConfig`).

    Two crops of one object overlap where both robots saw it and two distinct objects hardly
    interpenetrate, so a right transform overlays alike objects; a wrong one (look-alike rooms,
    a shifted row of chairs) overlays a bed on a table, a desk on a sofa."""
    si, ri = np.nonzero(src.placed & src.has_box)[0], np.nonzero(ref.placed & ref.has_box)[0]
    if not len(si) or not len(ri):
        return 0, 0
    pairs = _pair_grid(si, ri)
    over = box_overlap(T, src, ref, pairs) >= config.conflict_overlap
    if not over.any():
        return 0, 0
    a, b = pairs[over, 0], pairs[over, 1]
    alike = _alike(a, b, sim, src_labels, ref_labels, config.conflict_similarity, config.conflict_label_free)
    with_alike = set(a[alike].tolist())
    return len(with_alike), len(set(a.tolist()) - with_alike)
