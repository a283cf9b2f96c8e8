"""Geometric verification of two fragments: candidate matches -> transform -> verified matches.

The overlap verdict that merging relies on (issue 5, "Registration and verification"): two
fragments overlap when their embeddings agree (the alignment score) AND a rigid transform puts at
least ``min_verified`` matched objects on top of each other, with enough distinctive evidence
(look-alike candidates count fractionally); two rooms that look alike but cannot be put into one
frame are therefore not merged. Defaults chosen on the baseline encoder, seed 0, 200 + 200 pairs:
synthetic recall 0.875 at 4 false overlaps of 200, ScanNet layouts 0.895 at 0 of 200.

Candidates are each source node's ``top_k`` most similar reference nodes (not only the mutual
nearest neighbours, so a node whose best match is a look-alike still contributes its true
partner), registered by :func:`~sgalign_server.matching.box_registration.register_boxes`. Once
the transform is known, the verified matches are the one-to-one assignment (Hungarian, by
similarity) among all node pairs that the transform puts together and whose similarity reaches
``min_similarity``: geometry finds partners the embedding ranked low.
"""

from __future__ import annotations

from dataclasses import dataclass, field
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
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)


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


def geometric_assignment(T: np.ndarray, src: NodeGeometry, ref: NodeGeometry, sim: np.ndarray,
                         src_labels: Sequence[str | None], ref_labels: Sequence[str | None],
                         config: AssociationConfig = AssociationConfig(),
                         preferred: Sequence[Match] = ()) -> list[Match]:
    """One-to-one node matches of two fragments put into one frame by ``T`` (4, 4) ref-from-src.

    A pair is allowed when its boxes overlap (:func:`box_overlap` >= ``min_overlap``; centres
    within ``max_distance`` when a side has no box) and it is alike: similarity >= ``min_similarity``
    and either one (non-empty) label on both sides or similarity >= ``label_free_similarity``. The
    ``preferred`` matches (the verified ones) are allowed too. Among the allowed pairs the
    assignment maximises overlap + similarity (+ 1 for a preferred pair), Hungarian
    (``scipy.optimize.linear_sum_assignment``), so a crop is given to the one object it overlaps
    most and two nodes of one fragment never share a partner."""
    sim = np.asarray(sim, dtype=np.float64)
    ns, nr = sim.shape
    if not ns or not nr:
        return []
    si, ri = np.nonzero(src.placed)[0], np.nonzero(ref.placed)[0]
    gain = np.zeros((ns, nr))
    if len(si) and len(ri):
        pairs = np.stack(np.meshgrid(si, ri, indexing="ij"), axis=-1).reshape(-1, 2)
        a, b = pairs[:, 0], pairs[:, 1]
        boxed = src.has_box[a] & ref.has_box[b]
        over = box_overlap(np.asarray(T, dtype=np.float64), src, ref, pairs)
        dist = np.linalg.norm(src.centres[a] @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3] - ref.centres[b], axis=1)
        near = np.where(boxed, over >= config.min_overlap, dist < config.max_distance)
        ls = np.array([x or "" for x in src_labels], dtype=object)[a]
        lr = np.array([x or "" for x in ref_labels], dtype=object)[b]
        same_label = (ls == lr) & (ls != "")
        s_ab = sim[a, b]
        ok = near & (s_ab >= config.min_similarity) & (same_label | (s_ab >= config.label_free_similarity))
        gain[a[ok], b[ok]] = np.where(boxed[ok], over[ok], 1.0) + s_ab[ok] + 1e-6
    for m in preferred:
        gain[m.source, m.reference] = max(gain[m.source, m.reference], 1.0 + sim[m.source, m.reference] + 1e-6) + 1.0
    if not (gain > 0).any():
        return []
    rows, cols = linear_sum_assignment(gain, maximize=True)
    return sorted((Match(int(i), int(j), float(sim[i, j])) for i, j in zip(rows, cols) if gain[i, j] > 0),
                  key=lambda m: m.source)


def verify_pair(source: Fragment, reference: Fragment, sim: np.ndarray, config: VerifyConfig = VerifyConfig(), *,
                src_embeddings: np.ndarray | None = None, ref_embeddings: np.ndarray | None = None,
                src_geometry: NodeGeometry | None = None, ref_geometry: NodeGeometry | None = None) -> Verification:
    """Register ``source`` onto ``reference`` from the similarity matrix ``sim`` float (Ns, Nr) and
    verify the matches. Embeddings (for the alignment score) and precomputed geometry are optional."""
    sim = np.asarray(sim, dtype=np.float64)
    src = src_geometry or node_geometry(source)
    ref = ref_geometry or node_geometry(reference)
    score = alignment_score(src_embeddings, ref_embeddings) if src_embeddings is not None else float("nan")
    src_placed, ref_placed = src.placed, ref.placed
    cands = tuple(m for m in top_k_matches(sim, config.top_k, config.min_candidate_similarity)
                  if src_placed[m.source] and ref_placed[m.reference])
    if not cands or score < config.min_alignment_score:  # cannot overlap: skip the registration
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
    overlaps = (len(verified) >= config.min_verified and evidence >= config.min_evidence
                and not score < config.min_alignment_score)  # NaN score (no embeddings): geometry decides
    return Verification(cands, verified, reg, score, evidence, overlaps)
