"""map_merge.oriented: a link verified in one direction, read from either fragment (with or without its candidates)."""

from __future__ import annotations

import numpy as np
import pytest

from sgalign_client.geometry import yaw_transform
from sgalign_server.map_merge import oriented
from sgalign_server.matching.global_map import PairLink
from sgalign_server.matching.registration import Registration
from sgalign_server.matching.similarity import Match
from sgalign_server.matching.verify import Verification


def _link() -> PairLink:
    T = yaw_transform(0.7, [1.0, -2.0, 0.3])
    reg = Registration(T, np.array([0, 1, 2]), 0.01, np.array([0.01, 0.0, 0.02]), 0.8)
    cands = (Match(0, 4, 0.9), Match(1, 2, 0.8, 2), Match(2, 0, 0.7))
    verified = (Match(0, 4, 0.9), Match(1, 2, 0.8), Match(2, 0, 0.7))
    return PairLink("a", "b", Verification(cands, verified, reg, 0.6, 2.5, True))


def test_oriented_from_the_source_is_the_link_itself() -> None:
    link = _link()
    assert oriented(link, "a") is link.verification


def test_oriented_from_the_reference_inverts_the_transform_and_swaps_the_matches() -> None:
    link = _link()
    v = oriented(link, "b")
    np.testing.assert_allclose(v.registration.T @ link.verification.registration.T, np.eye(4), atol=1e-12)
    assert [(m.source, m.reference) for m in v.verified] == [(0, 2), (2, 1), (4, 0)]  # sorted by source
    assert [(m.source, m.reference, m.rank) for m in v.candidates] == [(4, 0, 1), (2, 1, 2), (0, 2, 1)]
    assert (v.overlaps, v.evidence, v.alignment_score, v.registration.rmse) == (True, 2.5, 0.6, 0.01)


def test_oriented_refuses_a_fragment_outside_the_link() -> None:
    with pytest.raises(ValueError, match="not part of link"):
        oriented(_link(), "c")


def test_oriented_without_candidates_is_the_same_verification_less_its_candidate_list() -> None:
    import dataclasses

    link = _link()
    for side in ("a", "b"):
        full, lean = oriented(link, side), oriented(link, side, candidates=False)
        assert lean.candidates == ()
        assert dataclasses.replace(full, candidates=()) == dataclasses.replace(lean, registration=full.registration)
        np.testing.assert_array_equal(lean.registration.T, full.registration.T)
