"""Cosine similarity between node embeddings and the matches read off it (numpy only).

Shared by the benchmark (:mod:`sgalign_server.evaluate`) and the service's matching path.
Every function is deterministic: ties go to the lower index.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Match:
    """A candidate correspondence: source node ``source`` (row) to reference node ``reference`` (column).

    ``rank`` is the reference's position (1 = best) among the source node's candidates.
    """

    source: int
    reference: int
    similarity: float
    rank: int = 1


def l2_normalise(x: np.ndarray) -> np.ndarray:
    """Rows scaled to unit length, float32 (N, D); all-zero rows stay zero."""
    x = np.asarray(x, dtype=np.float32)
    if x.ndim != 2:
        raise ValueError(f"embeddings must have shape (N, D), got {x.shape}")
    norms = np.linalg.norm(x, axis=1, keepdims=True)
    return x / np.where(norms > 0, norms, 1.0)


def cosine_similarity(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """float32 (Na, Nb) cosine similarities between the rows of ``a`` (Na, D) and ``b`` (Nb, D).

    Rows are normalised here, so un-normalised input is fine; a zero row has similarity 0 to all.
    """
    a_n, b_n = l2_normalise(a), l2_normalise(b)
    if a_n.shape[1] != b_n.shape[1]:
        raise ValueError(f"embedding sizes differ: {a_n.shape[1]} vs {b_n.shape[1]}")
    return a_n @ b_n.T


def mutual_nearest_neighbours(sim: np.ndarray, min_similarity: float = -np.inf) -> list[Match]:
    """Pairs (i, j) where j is i's best column and i is j's best row, sorted by source index.

    ``sim`` is (Na, Nb). ``np.argmax`` breaks ties by the lower index, so the result is deterministic.
    """
    sim = np.asarray(sim)
    if sim.ndim != 2 or 0 in sim.shape:
        return []
    best_col = np.argmax(sim, axis=1)  # (Na,)
    best_row = np.argmax(sim, axis=0)  # (Nb,)
    rows = np.nonzero(best_row[best_col] == np.arange(sim.shape[0]))[0]
    return [
        Match(int(i), int(best_col[i]), float(sim[i, best_col[i]]), 1)
        for i in rows
        if sim[i, best_col[i]] >= min_similarity
    ]


def top_k_matches(sim: np.ndarray, k: int = 1, min_similarity: float = -np.inf) -> list[Match]:
    """For every source row its ``k`` best reference columns with similarity >= ``min_similarity``.

    Sorted by source index, then rank. Ties go to the lower column index (stable sort).
    """
    sim = np.asarray(sim)
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if sim.ndim != 2 or 0 in sim.shape:
        return []
    k = min(k, sim.shape[1])
    order = np.argsort(-sim, axis=1, kind="stable")[:, :k]  # (Na, k)
    out: list[Match] = []
    for i in range(sim.shape[0]):
        for r, j in enumerate(order[i]):
            s = float(sim[i, j])
            if s >= min_similarity:
                out.append(Match(i, int(j), s, r + 1))
    return out
