"""Multi-robot scenarios: one scan cut into k overlapping fragments, each in its own frame.

The scan is cut into k consecutive slabs along a random direction of the floor plane; each slab
is widened by an overlap band so neighbouring robots see some objects in common (objects are
cropped to their slab exactly as in the pair protocol). Each fragment is then mapped into its own
random frame; the ground truth is the pose of every fragment in the scan frame, and node ids stay
the scan's object ids (so "same id in two fragments" is the true correspondence).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sgalign_client.fragment import Fragment
from sgalign_client.geometry import invert, transform_fragment
from sgalign_server.data.protocol import _projections, crop_scan, derive_fragment, sample_transform, scan_id_of
from sgalign_server.data.regions import Slab


@dataclass(frozen=True)
class Scenario:
    """k fragments of one scan. ``T_scan_from_fragment[i]`` float64 (4, 4) is fragment i's true pose."""

    scan_id: str
    fragments: tuple[Fragment, ...]
    T_scan_from_fragment: tuple[np.ndarray, ...]


def cut_scenario(scan: Fragment, k: int, rng: np.random.Generator, *, overlap: float = 0.35,
                 transform: str = "random", derive: tuple[str, ...] = (), min_points: int = 50,
                 sessions: tuple[str, ...] | None = None) -> Scenario:
    """Cut ``scan`` into ``k`` overlapping fragments (``overlap``: the band each slab extends into
    its neighbours, as a share of one slab's width). Derived modalities are derived per fragment,
    after cropping, as a robot would. The first fragment may keep identity if transform="identity"."""
    if k < 1:
        raise ValueError("k must be >= 1")
    phi = float(rng.uniform(0.0, 2.0 * math.pi))
    direction = np.array([math.cos(phi), math.sin(phi)])
    s = _projections(scan, direction)
    lo, hi = float(np.min(s)), float(np.max(s))
    width = (hi - lo) / k
    sid = scan_id_of(scan)
    fragments, poses = [], []
    for i in range(k):
        a = -math.inf if i == 0 else lo + i * width - overlap * width
        b = math.inf if i == k - 1 else lo + (i + 1) * width + overlap * width
        session = sessions[i] if sessions else f"robot{i + 1}"
        frag = crop_scan(scan, Slab(direction, a, b), session, min_points=min_points)
        if derive:
            frag = derive_fragment(frag, derive, rng)
        T_frag_from_scan = sample_transform(rng, transform)
        frag = transform_fragment(T_frag_from_scan, frag, frame=f"{sid}/{session}")
        fragments.append(frag.replace(session=session, key=f"{sid}/{session}"))
        poses.append(invert(T_frag_from_scan))
    return Scenario(sid, tuple(fragments), tuple(poses))
