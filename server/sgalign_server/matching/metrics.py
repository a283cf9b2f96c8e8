"""Benchmark metrics: node matching (SGAligner and SG-PGM conventions), the overlap check and
registration (pure numpy functions; see ../shared/docs/method.md, "Metrics").

Conventions fixed here, so every number in the benchmark means one thing:

* Embeddings are float (N, D) arrays, rows L2-normalised or not (cosine is taken here).
* ``anchors`` are ground-truth correspondences as int (A, 2) row indices
  ``[source index, reference index]``.
* **Ties count pessimistically.** A candidate whose similarity *equals* the true partner's ranks
  ahead of it: rank = 1 + #{other candidates with similarity >= the true partner's}. A matcher that
  gives every node the same vector therefore scores rank N, not 1. The same rule decides the
  alignment score's nearest neighbour (a tie between a source and a reference node goes to the
  source node, i.e. against overlap).
* ROC AUC is the Mann-Whitney statistic with ties counted 0.5.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from sgalign_server.matching.similarity import l2_normalise

HITS_AT: tuple[int, ...] = (1, 3, 5)


def _anchors(anchors: np.ndarray | Sequence[Sequence[int]], n_src: int, n_ref: int) -> np.ndarray:
    a = np.asarray(anchors, dtype=np.int64).reshape(-1, 2)
    if a.size and (a[:, 0].min() < 0 or a[:, 0].max() >= n_src or a[:, 1].min() < 0 or a[:, 1].max() >= n_ref):
        raise ValueError(f"anchors out of range for {n_src} source and {n_ref} reference nodes")
    return a


# -- node matching ----------------------------------------------------------------------------
def sgaligner_ranks(src: np.ndarray, ref: np.ndarray, anchors: np.ndarray | Sequence[Sequence[int]]) -> np.ndarray:
    """Rank of each anchor's true partner among ALL other nodes of both graphs (SGAligner).

    For anchor (i, j), the candidates are every source node except i and every reference node;
    rank = 1 + #{candidates other than ref j with cosine >= cos(src i, ref j)}.
    Returns int64 (A,), 1-based.
    """
    s, r = l2_normalise(src), l2_normalise(ref)
    a = _anchors(anchors, len(s), len(r))
    if not len(a):
        return np.zeros(0, dtype=np.int64)
    joint = np.concatenate([s, r], axis=0)  # (Ns + Nr, D)
    sims = s[a[:, 0]] @ joint.T  # (A, Ns + Nr)
    true_col = len(s) + a[:, 1]
    true = sims[np.arange(len(a)), true_col][:, None]  # (A, 1)
    ahead = sims >= true
    ahead[np.arange(len(a)), a[:, 0]] = False  # self excluded
    ahead[np.arange(len(a)), true_col] = False  # the partner itself
    return 1 + ahead.sum(axis=1).astype(np.int64)


def pgm_ranks(src: np.ndarray, ref: np.ndarray, anchors: np.ndarray | Sequence[Sequence[int]]) -> np.ndarray:
    """Rank of each anchor's true partner among the reference nodes only (SG-PGM). int64 (A,)."""
    s, r = l2_normalise(src), l2_normalise(ref)
    a = _anchors(anchors, len(s), len(r))
    if not len(a):
        return np.zeros(0, dtype=np.int64)
    sims = s[a[:, 0]] @ r.T  # (A, Nr)
    true = sims[np.arange(len(a)), a[:, 1]][:, None]
    ahead = sims >= true
    ahead[np.arange(len(a)), a[:, 1]] = False
    return 1 + ahead.sum(axis=1).astype(np.int64)


@dataclass(frozen=True)
class RankMetrics:
    """MRR and Hits@K (shares in [0, 1]) over ``n`` anchors (pooled) or ``n`` pairs (per pair)."""

    mrr: float
    hits: dict[int, float]
    n: int


def rank_metrics(ranks: np.ndarray, ks: Sequence[int] = HITS_AT) -> RankMetrics:
    """MRR = mean 1/r, Hits@K = share of r <= K, over one flat array of 1-based ranks.

    An empty array gives NaN for every figure (there is nothing to average).
    """
    r = np.asarray(ranks, dtype=np.float64).reshape(-1)
    if (r < 1).any():
        raise ValueError("ranks are 1-based")
    if not len(r):
        return RankMetrics(math.nan, {k: math.nan for k in ks}, 0)
    return RankMetrics(float(np.mean(1.0 / r)), {k: float(np.mean(r <= k)) for k in ks}, int(len(r)))


def pooled_rank_metrics(ranks_per_pair: Sequence[np.ndarray], ks: Sequence[int] = HITS_AT) -> RankMetrics:
    """The SGAligner aggregation: all anchors of all pairs in one pool (big pairs weigh more)."""
    flat = [np.asarray(r).reshape(-1) for r in ranks_per_pair]
    return rank_metrics(np.concatenate(flat) if flat else np.zeros(0), ks)


def per_pair_rank_metrics(ranks_per_pair: Sequence[np.ndarray], ks: Sequence[int] = HITS_AT) -> RankMetrics:
    """The SG-PGM aggregation: MRR and Hits@K per pair, then the mean over pairs.

    Pairs without anchors (non-overlapping pairs) are left out; ``n`` counts the pairs used.
    """
    per = [rank_metrics(r, ks) for r in ranks_per_pair if len(np.asarray(r).reshape(-1))]
    if not per:
        return RankMetrics(math.nan, {k: math.nan for k in ks}, 0)
    return RankMetrics(
        float(np.mean([m.mrr for m in per])), {k: float(np.mean([m.hits[k] for m in per])) for k in ks}, len(per)
    )


# -- the overlap check ------------------------------------------------------------------------
def alignment_score(src: np.ndarray, ref: np.ndarray) -> float:
    """SGAligner's alignment score, in [0, 1].

    a = min(1, (1 / N_ref) * #{source nodes whose nearest neighbour among all other nodes of both
    graphs is a reference node}). method.md's normalisation by N_ref can exceed 1 when the source
    has more nodes than the reference; it saturates at 1 here so the score stays a share. A tie
    between the best source and the best reference candidate counts against overlap. No source
    or no reference nodes gives 0.
    """
    return AlignmentQuery(src).score(ref)[0]


class AlignmentQuery:
    """:func:`alignment_score` of one source against many references: the source's rows are
    normalised and its best similarity to its own other nodes computed once, not per reference.
    :meth:`score` gives the same number as :func:`alignment_score` (the same operations on the same
    arrays) and the cosine similarities (Ns, Nr) it was computed from."""

    def __init__(self, src: np.ndarray):
        self.s = l2_normalise(src)
        if len(self.s) > 1:
            ss = self.s @ self.s.T  # (Ns, Ns)
            np.fill_diagonal(ss, -np.inf)
            self.best_src = ss.max(axis=1)
        else:
            self.best_src = np.full(len(self.s), -np.inf)

    def score(self, ref: np.ndarray) -> tuple[float, np.ndarray]:
        """(alignment score, float32 (Ns, Nr) cosine similarities) against ``ref`` (Nr, D)."""
        r = l2_normalise(ref)
        sim = self.s @ r.T
        if not len(self.s) or not len(r):
            return 0.0, sim
        hits = int(np.sum(sim.max(axis=1) > self.best_src))
        return min(1.0, hits / len(r)), sim


def roc_auc(scores: Sequence[float], labels: Sequence[bool]) -> float | None:
    """Area under the ROC curve, the Mann-Whitney U statistic over (positive, negative) score pairs
    with ties counted 0.5. None when one class is absent (the area is undefined)."""
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    y = np.asarray(labels, dtype=bool).reshape(-1)
    if s.shape != y.shape:
        raise ValueError(f"{len(s)} scores for {len(y)} labels")
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return None
    # Mid-ranks of the pooled scores: sum of positive ranks -> U (O(n log n), exact with ties).
    order = np.argsort(s, kind="stable")
    sorted_s = s[order]
    ranks = np.empty(len(s), dtype=np.float64)
    _, start, counts = np.unique(sorted_s, return_index=True, return_counts=True)
    mid = start + (counts + 1) / 2.0  # 1-based mid-rank of each tie group
    ranks[order] = np.repeat(mid, counts)
    u = ranks[y].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u / (n_pos * n_neg))


@dataclass(frozen=True)
class OverlapMetrics:
    """The overlap check at one threshold: predict overlap when score >= threshold.

    Precision is 0 when nothing is predicted positive, recall 0 when there is no positive,
    F1 0 when precision + recall is 0; ``auc`` is None when one class is absent.
    """

    threshold: float
    precision: float
    recall: float
    f1: float
    auc: float | None
    n_positive: int
    n_negative: int


def overlap_metrics(scores: Sequence[float], labels: Sequence[bool], threshold: float = 0.5) -> OverlapMetrics:
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    y = np.asarray(labels, dtype=bool).reshape(-1)
    if s.shape != y.shape:
        raise ValueError(f"{len(s)} scores for {len(y)} labels")
    pred = s >= threshold
    tp = int(np.sum(pred & y))
    fp = int(np.sum(pred & ~y))
    fn = int(np.sum(~pred & y))
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return OverlapMetrics(float(threshold), precision, recall, f1, roc_auc(s, y), int(y.sum()), int((~y).sum()))


# -- registration -----------------------------------------------------------------------------
#: Registration succeeds when the RMSE of corresponding centroids is below this (metres).
REGISTRATION_SUCCESS_RMSE_M = 0.2


@dataclass(frozen=True)
class RegistrationError:
    """One pair's registration error: RMSE (m) of ground-truth-corresponding source points mapped
    by the estimated vs the true transform, rotation error (deg), translation error (m)."""

    rmse: float
    rre_deg: float
    rte_m: float

    @property
    def success(self) -> bool:
        return self.rmse < REGISTRATION_SUCCESS_RMSE_M


def registration_error(T_est: np.ndarray, T_true: np.ndarray, src_points: np.ndarray) -> RegistrationError:
    """``T_est``/``T_true`` float64 (4, 4) reference-from-source; ``src_points`` float (K, 3), the
    source centroids (or points) of the ground-truth correspondences. K = 0 gives RMSE NaN."""
    T_est, T_true = np.asarray(T_est, dtype=np.float64), np.asarray(T_true, dtype=np.float64)
    p = np.asarray(src_points, dtype=np.float64).reshape(-1, 3)
    diff = (p @ T_est[:3, :3].T + T_est[:3, 3]) - (p @ T_true[:3, :3].T + T_true[:3, 3])
    rmse = float(np.sqrt(np.mean(np.sum(diff**2, axis=1)))) if len(p) else math.nan
    cos = (np.trace(T_est[:3, :3].T @ T_true[:3, :3]) - 1.0) / 2.0
    rre = math.degrees(math.acos(float(np.clip(cos, -1.0, 1.0))))
    rte = float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))
    return RegistrationError(rmse, rre, rte)


@dataclass(frozen=True)
class RegistrationSummary:
    """Over ``n`` overlapping pairs, ``n_estimated`` of which got a transform.

    A pair without an estimate counts as a failure and as an infinite error in the medians
    (pessimistic); a median that is infinite (more than half without an estimate) is None.
    """

    success_rate: float
    median_rre_deg: float | None
    median_rte_m: float | None
    median_rmse_m: float | None
    n: int
    n_estimated: int


def summarise_registration(errors: Sequence[RegistrationError | None]) -> RegistrationSummary | None:
    """None when ``errors`` is empty or no pair got an estimate (the matcher gives no transform)."""
    errs = list(errors)
    done = [e for e in errs if e is not None]
    if not done:
        return None

    def median(values: list[float]) -> float | None:
        m = float(np.median(np.asarray(values + [math.inf] * (len(errs) - len(done)))))
        return m if math.isfinite(m) else None

    ok = sum(1 for e in done if e.success)
    return RegistrationSummary(
        success_rate=ok / len(errs),
        median_rre_deg=median([e.rre_deg for e in done]),
        median_rte_m=median([e.rte_m for e in done]),
        median_rmse_m=median([e.rmse if math.isfinite(e.rmse) else math.inf for e in done]),
        n=len(errs),
        n_estimated=len(done),
    )


def best_threshold(scores: Sequence[float], labels: Sequence[bool], gate: Sequence[bool] | None = None) -> OverlapMetrics:
    """The overlap check at the threshold with the highest F1 on these scores (for calibration).

    Candidates are the gaps between consecutive distinct scores: the threshold returned lies midway
    between the lowest score it accepts and the next lower score, so it does not sit on a sample.
    Ties in F1 go to the higher threshold (fewer false overlaps). With ``gate`` (bool per pair,
    e.g. a geometric verification), a pair is predicted to overlap when its score reaches the
    threshold AND its gate is set; precision, recall and F1 are those of that verdict (the AUC
    stays the score's)."""
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    y = np.asarray(labels, dtype=bool).reshape(-1)
    g = np.ones_like(y) if gate is None else np.asarray(gate, dtype=bool).reshape(-1)
    if s.shape != y.shape or g.shape != y.shape:
        raise ValueError(f"{len(s)} scores, {len(y)} labels and {len(g)} gates")
    if s.size == 0:
        raise ValueError("best_threshold: no scores")
    auc = roc_auc(s, y)
    values = np.unique(s)  # ascending
    best: OverlapMetrics | None = None
    for k, v in enumerate(values):
        t = float((v + (values[k - 1] if k else v - 0.01)) / 2)
        pred = (s >= t) & g
        tp, fp, fn = int(np.sum(pred & y)), int(np.sum(pred & ~y)), int(np.sum(~pred & y))
        precision = tp / (tp + fp) if tp + fp else 0.0
        recall = tp / (tp + fn) if tp + fn else 0.0
        f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
        if best is None or f1 >= best.f1:
            best = OverlapMetrics(t, precision, recall, f1, auc, int(y.sum()), int((~y).sum()))
    return best  # type: ignore[return-value]
