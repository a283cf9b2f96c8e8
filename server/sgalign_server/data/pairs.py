"""The value type every benchmark, trainer and test shares: one source/reference pair."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sgalign_client.fragment import Fragment


@dataclass(frozen=True)
class ScenePair:
    """Two sub-scans and their ground truth.

    Args:
        source: the source fragment (its own frame).
        reference: the reference fragment (its own frame; for positives it is the second
            sub-scan mapped by the random transform).
        correspondences: ground-truth (source node id, reference node id) pairs, sorted.
        overlap: True when the two come from one scan and share objects.
        T_ref_from_src: float64 (4, 4) true transform from source to reference frame, or None
            for pairs of different scans.
        scan_id: the scan (for negatives: "scanA|scanB").
        derived: modalities produced by a deriver rather than given by the data, e.g. {"R", "S"}.
        meta: free information (overlap ratio, seed, ...).
    """

    source: Fragment
    reference: Fragment
    correspondences: tuple[tuple[str, str], ...]
    overlap: bool
    T_ref_from_src: np.ndarray | None
    scan_id: str = ""
    derived: frozenset[str] = frozenset()
    meta: dict = field(default_factory=dict)
