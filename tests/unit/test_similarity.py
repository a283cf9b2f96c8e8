"""Cosine similarity, mutual nearest neighbours and top-k matches."""

from __future__ import annotations

import numpy as np
import pytest

from sgalign_server.matching.similarity import cosine_similarity, mutual_nearest_neighbours, top_k_matches


def test_cosine_similarity_normalises_and_handles_zero_rows():
    a = np.array([[2.0, 0.0], [0.0, 0.0]])
    b = np.array([[1.0, 1.0], [0.0, -3.0]])
    sim = cosine_similarity(a, b)
    assert sim.dtype == np.float32 and sim.shape == (2, 2)
    np.testing.assert_allclose(sim, [[np.sqrt(0.5), 0.0], [0.0, 0.0]], atol=1e-6)
    with pytest.raises(ValueError, match="sizes differ"):
        cosine_similarity(a, np.ones((1, 3)))


def test_mutual_nearest_neighbours():
    sim = np.array([
        [0.9, 0.1, 0.0],
        [0.8, 0.2, 0.1],  # best is column 0, but column 0 prefers row 0: not mutual
        [0.0, 0.3, 0.7],
    ])
    got = [(m.source, m.reference) for m in mutual_nearest_neighbours(sim)]
    assert got == [(0, 0), (2, 2)]
    assert [(m.source, m.reference) for m in mutual_nearest_neighbours(sim, min_similarity=0.8)] == [(0, 0)]
    assert mutual_nearest_neighbours(np.zeros((0, 3))) == []


def test_mutual_nearest_neighbours_ties_go_to_lower_index():
    sim = np.ones((2, 2))
    assert [(m.source, m.reference) for m in mutual_nearest_neighbours(sim)] == [(0, 0)]


def test_top_k_matches_order_and_threshold():
    sim = np.array([[0.1, 0.9, 0.5], [0.4, 0.4, 0.2]])
    got = [(m.source, m.reference, m.rank) for m in top_k_matches(sim, k=2)]
    assert got == [(0, 1, 1), (0, 2, 2), (1, 0, 1), (1, 1, 2)]  # the tie keeps column order
    got = [(m.source, m.reference) for m in top_k_matches(sim, k=5, min_similarity=0.45)]
    assert got == [(0, 1), (0, 2)]
    with pytest.raises(ValueError):
        top_k_matches(sim, k=0)
