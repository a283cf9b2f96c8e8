"""A learned merge verdict on what a verification measured: boosted trees or logistic regression.

The hand-set merge verdict (:data:`~sgalign_server.matching.verify.MERGE_VERIFY`: enough verified
matches, enough distinctive evidence, few overlay conflicts, little unseen space) weighs its
measurements by thresholds chosen one at a time. A learned verdict weighs the same measurements,
and a few more (the registration's confidence and residual, how alike the verified matches are,
how much of the smaller fragment they cover), jointly: the probability that the link is right
(by default: the transform is right, RMSE of the shared objects' centres < 0.2 m, or the node
links the merge draws under it join the same objects; ``fit_verdict.LABELS``), fitted on verified
fragment pairs of merge scenarios cut from training scans and on pairs of fragments of different
places (``sgalign-server fit-verdict``). Two kinds:

* :class:`TreeVerdict` (format 2, fit-verdict's default since session 21): gradient-boosted
  regression trees, fitted by scikit-learn's ``HistGradientBoostingClassifier`` and stored as
  plain node arrays, evaluated here in numpy (no pickle in a checkpoint, no scikit-learn needed to
  serve). Trees can weigh one measurement by the others (an interaction), which a weighted sum
  cannot: held-out log loss 0.082 -> 0.073 on the shipped model's examples (docs/RESULTS.md,
  section 0v).
* :class:`VerdictModel` (format 1): L2-regularised logistic regression (numpy, scipy).

Either is stored in the encoder checkpoint's meta (key ``merge_verdict``; :func:`verdict_from_dict`
reads both), since the similarities it reads depend on the embedding, and records the model
version it was fitted with. A pair is linked when the probability reaches the model's
``threshold`` (chosen on the merge scenarios of ScanNet layouts validation scans) and at least the
model's ``min_verified`` matches were verified (the evidence rules' ``VerifyConfig.min_verified``
does not apply to it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Mapping, Sequence

import numpy as np

#: The measurements, in order; the model reads them, the share of verified matches with points on
#: both sides (``points_share``: 0 for box-only maps such as ScanNet layouts, 1 where every object
#: has a point cloud), and each measurement times that share (:data:`FEATURES`), so the weights
#: can differ between fragments registered on boxes alone and those refined on points.
MEASUREMENTS = (
    "log1p_verified",  # log(1 + verified matches)
    "evidence",  # their summed dual-softmax weight (look-alikes count fractionally)
    "score_max",  # the larger alignment score of the two directions
    "score_min",  # the smaller one
    "similarity_mean",  # mean similarity of the verified matches
    "similarity_min",  # their smallest similarity
    "conflict_share",  # overlay conflicts / overlapping source boxes (0 when none overlap)
    "log1p_alike",  # log(1 + source boxes laid onto an alike reference box)
    "log1p_conflicts",  # log(1 + source boxes laid only onto unlike ones)
    "unseen_share",  # boxes put inside the other's extent onto nothing / those put inside (both ways)
    "log1p_inside",  # log(1 + boxes put inside the other's extent, both ways)
    "registration_confidence",  # Registration.confidence
    "registration_rmse",  # metres
    "log1p_inliers",  # log(1 + the registration's inlier candidates)
    "verified_share",  # verified matches / placed nodes of the smaller fragment
    "evidence_per_match",  # evidence / verified matches
    "log1p_candidates",  # log(1 + candidate matches tried)
)
FEATURES = MEASUREMENTS + ("points_share",) + tuple(f"{m}*points_share" for m in MEASUREMENTS)

FORMAT = 1  # VerdictModel's stored format
TREE_FORMAT = 2  # TreeVerdict's


def verdict_features(*, verified_similarities: Sequence[float], evidence: float, scores: tuple[float, float],
                     overlay: tuple[int, int], inside: int, unseen: int, registration_confidence: float,
                     registration_rmse: float, inliers: int, candidates: int, placed: tuple[int, int],
                     points_share: float) -> np.ndarray:
    """float64 (len(FEATURES),): the features of one verification, in :data:`FEATURES` order."""
    sims = np.asarray(verified_similarities, dtype=np.float64)
    n = len(sims)
    alike, conflicts = overlay
    overlapping = alike + conflicts
    m = np.array([
        math.log1p(n), evidence, max(scores), min(scores),
        float(sims.mean()) if n else 0.0, float(sims.min()) if n else 0.0,
        conflicts / overlapping if overlapping else 0.0, math.log1p(alike), math.log1p(conflicts),
        unseen / max(inside, 1), math.log1p(inside),
        registration_confidence, registration_rmse, math.log1p(inliers),
        n / max(min(placed), 1), evidence / max(n, 1), math.log1p(candidates),
    ], dtype=np.float64)
    return np.concatenate([m, [points_share], m * points_share])


class _Verdict:
    """What both kinds share: the checks of the decision's settings, the decision, a new threshold."""

    features: tuple[str, ...]
    threshold: float
    min_verified: int

    def probability(self, x: np.ndarray) -> np.ndarray:  # pragma: no cover - each kind has its own
        raise NotImplementedError

    def _check(self) -> None:
        if self.features != FEATURES:
            raise ValueError(f"merge verdict: features {list(self.features)} are not this code's {list(FEATURES)}")
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"merge verdict: threshold must lie in (0, 1), got {self.threshold}")
        if self.min_verified < 1:
            raise ValueError(f"merge verdict: min_verified must be >= 1, got {self.min_verified}")

    def accepts(self, x: np.ndarray, verified: int) -> bool:
        """Whether a pair with measurements ``x`` and ``verified`` verified matches is linked."""
        return verified >= self.min_verified and bool(self.probability(x) >= self.threshold)

    def with_threshold(self, threshold: float, min_verified: int | None = None):  # noqa: ANN201 - the same kind
        """The same model with another threshold (and ``min_verified``)."""
        return replace(self, threshold=float(threshold),
                       min_verified=self.min_verified if min_verified is None else int(min_verified))


@dataclass(frozen=True)
class VerdictModel(_Verdict):
    """Standardised-feature logistic regression: ``p = sigmoid(w . (x - mean) / scale + bias)``."""

    mean: tuple[float, ...]
    scale: tuple[float, ...]
    weights: tuple[float, ...]
    bias: float
    threshold: float
    model_version: str = ""  # the encoder version whose embeddings it was fitted on
    features: tuple[str, ...] = FEATURES
    min_verified: int = 3  # verified matches a linked pair needs (chosen with the threshold)

    def __post_init__(self) -> None:
        self._check()
        if not (len(self.mean) == len(self.scale) == len(self.weights) == len(FEATURES)):
            raise ValueError(f"merge verdict: expected {len(FEATURES)} means, scales and weights")

    def probability(self, x: np.ndarray) -> np.ndarray:
        """The probability that the link is right, per row of ``x`` (..., len(FEATURES))."""
        z = (np.asarray(x, dtype=np.float64) - np.asarray(self.mean)) / np.asarray(self.scale)
        return 1.0 / (1.0 + np.exp(-(z @ np.asarray(self.weights) + self.bias)))

    def to_dict(self) -> dict:
        return {"format": FORMAT, "features": list(self.features), "mean": list(self.mean), "scale": list(self.scale),
                "weights": list(self.weights), "bias": self.bias, "threshold": self.threshold,
                "model_version": self.model_version, "min_verified": self.min_verified}

    @classmethod
    def from_dict(cls, d: Mapping) -> "VerdictModel":
        if d.get("format") != FORMAT:
            raise ValueError(f"merge verdict: format {d.get('format')!r}, this code reads {FORMAT}")
        return cls(tuple(map(float, d["mean"])), tuple(map(float, d["scale"])), tuple(map(float, d["weights"])),
                   float(d["bias"]), float(d["threshold"]), str(d.get("model_version", "")), tuple(d["features"]),
                   int(d.get("min_verified", 3)))  # 3: the fixed minimum of the verdicts written before it


def fit_verdict(X: np.ndarray, y: np.ndarray, *, l2: float = 1e-2, threshold: float = 0.5,
                model_version: str = "", min_verified: int = 3) -> VerdictModel:
    """Fit on features ``X`` (n, len(FEATURES)) and labels ``y`` (n,) in {0, 1}: L2-regularised
    (``l2`` times the squared weights, bias free) mean log loss, minimised by scipy's L-BFGS-B.
    Deterministic for the same data."""
    from scipy.optimize import minimize

    X, y = _check_examples(X, y)
    mean, scale = X.mean(axis=0), X.std(axis=0)
    scale = np.where(scale > 1e-9, scale, 1.0)
    Z = (X - mean) / scale
    n, d = Z.shape

    def loss(theta: np.ndarray) -> tuple[float, np.ndarray]:
        w, b = theta[:d], theta[d]
        z = Z @ w + b
        # log(1 + e^z) - y z, stably
        value = float(np.mean(np.logaddexp(0.0, z) - y * z) + l2 * w @ w)
        p = 1.0 / (1.0 + np.exp(-z))
        grad = np.concatenate([Z.T @ (p - y) / n + 2 * l2 * w, [np.mean(p - y)]])
        return value, grad

    res = minimize(loss, np.zeros(d + 1), jac=True, method="L-BFGS-B", options={"maxiter": 1000, "gtol": 1e-10})
    if not res.success:
        raise RuntimeError(f"fit_verdict: the optimiser did not converge ({res.message})")
    w = res.x
    return VerdictModel(tuple(map(float, mean)), tuple(map(float, scale)), tuple(map(float, w[:d])), float(w[d]),
                        float(threshold), model_version, min_verified=int(min_verified))


#: The L2 weights :func:`choose_l2` tries.
L2_GRID = (1e-2, 1e-3, 1e-4, 1e-5, 1e-6)


def choose_l2(X: np.ndarray, y: np.ndarray, groups: np.ndarray, grid: Sequence[float] = L2_GRID,
              folds: int = 5) -> tuple[float, dict[float, float]]:
    """The L2 weight of ``grid`` with the lowest mean held-out log loss over ``folds`` folds of
    the examples, split by group (``groups`` (n,) ints: the scenario of each example, so pairs of
    one scenario are never on both sides); and the loss per weight."""
    losses = {l2: cross_validated_log_loss(lambda a, b: fit_verdict(a, b, l2=l2), X, y, groups, folds) for l2 in grid}
    return min(grid, key=lambda l2: (losses[l2], -l2)), losses


#: Settings of the boosted trees (scikit-learn's ``HistGradientBoostingClassifier``; no early
#: stopping, so the fit is deterministic for the same examples). Chosen by 5-fold cross-validation
#: over scenarios on the shipped model's fit-verdict examples against depth 3 and 15-leaf trees
#: (docs/RESULTS.md, section 0v, session 21).
TREE_PARAMS = {"max_depth": 4, "max_iter": 300, "learning_rate": 0.05, "l2_regularization": 1.0}


def _tuple_rows(rows, kind) -> tuple:  # noqa: ANN001 - per-tree sequences
    return tuple(tuple(kind(v) for v in row) for row in rows)


@dataclass(frozen=True)
class TreeVerdict(_Verdict):
    """Boosted regression trees on the features: ``p = sigmoid(baseline + sum of one leaf value per tree)``.

    Per tree and node (node 0 is the root): ``feature`` (the feature index, -1 at a leaf), ``split``
    (a row goes to ``left`` when its feature is <= ``split``, else to ``right``), ``missing_left``
    (where a NaN goes) and ``value`` (the leaf's value, 0 at inner nodes)."""

    baseline: float
    feature: tuple[tuple[int, ...], ...]
    split: tuple[tuple[float, ...], ...]
    left: tuple[tuple[int, ...], ...]
    right: tuple[tuple[int, ...], ...]
    missing_left: tuple[tuple[bool, ...], ...]
    value: tuple[tuple[float, ...], ...]
    threshold: float
    model_version: str = ""
    features: tuple[str, ...] = FEATURES
    min_verified: int = 3
    _arrays: tuple = field(default=(), init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self._check()
        rows = (self.feature, self.split, self.left, self.right, self.missing_left, self.value)
        if not self.feature or len({len(r) for r in rows}) != 1:
            raise ValueError("merge verdict: expected the same number (>= 1) of trees in every node array")
        for t, feats in enumerate(self.feature):
            n = len(feats)
            if n == 0 or any(len(r[t]) != n for r in rows):
                raise ValueError(f"merge verdict: tree {t}: node arrays of different lengths")
            for k in range(n):  # children come after their parent, so every walk ends at a leaf
                inner = feats[k] >= 0
                if inner and not (feats[k] < len(FEATURES) and k < self.left[t][k] < n and k < self.right[t][k] < n):
                    raise ValueError(f"merge verdict: tree {t}, node {k}: a feature or child out of range")
        # Padded (trees, nodes) arrays for :meth:`probability`; a leaf points at itself.
        T, N = len(self.feature), max(len(f) for f in self.feature)
        arrays = [np.full((T, N), -1, dtype=np.int64), np.zeros((T, N)), np.zeros((T, N), dtype=np.int64),
                  np.zeros((T, N), dtype=np.int64), np.zeros((T, N), dtype=bool), np.zeros((T, N))]
        for t in range(T):
            n = len(self.feature[t])
            for a, r in zip(arrays, rows):
                a[t, :n] = r[t]
            leaf = arrays[0][t, :n] < 0
            arrays[2][t, :n][leaf] = arrays[3][t, :n][leaf] = np.arange(n)[leaf]
        object.__setattr__(self, "_arrays", tuple(arrays))

    def probability(self, x: np.ndarray) -> np.ndarray:
        """The probability that the link is right, per row of ``x`` (..., len(FEATURES))."""
        x = np.asarray(x, dtype=np.float64)
        lead = x.shape[:-1]
        X = x.reshape(-1, x.shape[-1])
        feature, split, left, right, missing_left, value = self._arrays
        trees = np.arange(feature.shape[0])[None, :]
        node = np.zeros((X.shape[0], feature.shape[0]), dtype=np.int64)  # (rows, trees)
        while (f := feature[trees, node]).max(initial=-1) >= 0:  # until every row sits at a leaf of every tree
            v = X[np.arange(X.shape[0])[:, None], np.maximum(f, 0)]
            go_left = np.where(np.isnan(v), missing_left[trees, node], v <= split[trees, node])
            node = np.where(go_left, left[trees, node], right[trees, node])  # leaves point at themselves
        raw = self.baseline + value[trees, node].sum(axis=1)
        return (1.0 / (1.0 + np.exp(-raw))).reshape(lead)

    def to_dict(self) -> dict:
        return {"format": TREE_FORMAT, "kind": "boosted trees", "features": list(self.features),
                "baseline": self.baseline, "trees": [
                    {"feature": list(f), "split": list(s), "left": list(a), "right": list(b),
                     "missing_left": list(m), "value": list(v)}
                    for f, s, a, b, m, v in zip(self.feature, self.split, self.left, self.right, self.missing_left,
                                                self.value)],
                "threshold": self.threshold, "model_version": self.model_version, "min_verified": self.min_verified}

    @classmethod
    def from_dict(cls, d: Mapping) -> "TreeVerdict":
        if d.get("format") != TREE_FORMAT:
            raise ValueError(f"merge verdict: format {d.get('format')!r}, boosted trees are format {TREE_FORMAT}")
        trees = d["trees"]
        return cls(float(d["baseline"]), _tuple_rows((t["feature"] for t in trees), int),
                   _tuple_rows((t["split"] for t in trees), float), _tuple_rows((t["left"] for t in trees), int),
                   _tuple_rows((t["right"] for t in trees), int), _tuple_rows((t["missing_left"] for t in trees), bool),
                   _tuple_rows((t["value"] for t in trees), float), float(d["threshold"]),
                   str(d.get("model_version", "")), tuple(d["features"]), int(d["min_verified"]))


def verdict_from_dict(d: Mapping) -> "VerdictModel | TreeVerdict":
    """The verdict a checkpoint's ``merge_verdict`` record holds, of either kind (by its format)."""
    if d.get("format") == TREE_FORMAT:
        return TreeVerdict.from_dict(d)
    return VerdictModel.from_dict(d)


def _check_examples(X: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    X, y = np.asarray(X, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != len(FEATURES) or len(X) != len(y):
        raise ValueError(f"fit_verdict: X must be (n, {len(FEATURES)}) with one label per row; "
                         f"got {X.shape}, {y.shape}")
    if not (0 < y.sum() < len(y)):
        raise ValueError("fit_verdict: needs both right and wrong examples")
    return X, y


def fit_tree_verdict(X: np.ndarray, y: np.ndarray, *, threshold: float = 0.5, model_version: str = "",
                     min_verified: int = 3, params: Mapping | None = None) -> TreeVerdict:
    """Fit boosted trees (``params``, default :data:`TREE_PARAMS`) on features ``X`` (n,
    len(FEATURES)) and labels ``y`` (n,) in {0, 1} with scikit-learn, and export them.
    Deterministic for the same data."""
    from sklearn.ensemble import HistGradientBoostingClassifier

    X, y = _check_examples(X, y)
    clf = HistGradientBoostingClassifier(random_state=0, early_stopping=False, **dict(params or TREE_PARAMS))
    clf.fit(X, y)
    trees = [predictors[0].nodes for predictors in clf._predictors]  # one tree per iteration (binary)
    if any(t["is_categorical"].any() for t in trees):  # pragma: no cover - no categorical features are declared
        raise RuntimeError("fit_tree_verdict: categorical splits are not exported")
    return TreeVerdict(
        float(np.asarray(clf._baseline_prediction).ravel()[0]),
        _tuple_rows((np.where(t["is_leaf"], -1, t["feature_idx"]) for t in trees), int),
        _tuple_rows((np.where(t["is_leaf"], 0.0, t["num_threshold"]) for t in trees), float),
        _tuple_rows((np.where(t["is_leaf"], 0, t["left"]) for t in trees), int),
        _tuple_rows((np.where(t["is_leaf"], 0, t["right"]) for t in trees), int),
        _tuple_rows((t["missing_go_to_left"].astype(bool) & ~t["is_leaf"].astype(bool) for t in trees), bool),
        _tuple_rows((np.where(t["is_leaf"], t["value"], 0.0) for t in trees), float),
        float(threshold), model_version, min_verified=int(min_verified))


def cross_validated_log_loss(fit, X: np.ndarray, y: np.ndarray, groups: np.ndarray,  # noqa: ANN001 - X, y -> model
                             folds: int = 5) -> float:
    """Mean held-out log loss of ``fit(X, y)`` over ``folds`` folds split by group (as :func:`choose_l2`)."""
    groups, y = np.asarray(groups), np.asarray(y, dtype=np.float64)
    fold_of = np.unique(groups, return_inverse=True)[1] % folds
    ll = []
    for k in range(folds):
        held = fold_of == k
        if not held.any() or not (0 < y[~held].sum() < (~held).sum()):
            continue
        p = np.clip(fit(X[~held], y[~held]).probability(X[held]), 1e-12, 1 - 1e-12)
        ll.append(float(-np.mean(y[held] * np.log(p) + (1 - y[held]) * np.log1p(-p))))
    return float(np.mean(ll)) if ll else float("inf")
