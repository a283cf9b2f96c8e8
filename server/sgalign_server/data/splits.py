"""Fixed held-out splits of the ScanNet train scans (the layouts folder holds the train split only).

Splits are by *scene*, not by scan: ScanNet rescans one room several times (scene0011_00,
scene0011_01), and a rescan in training would leak its room into validation. A scene number
ending in 7 is validation (threshold calibration, model selection, the figures the shipped
weights are checked against); ending in 3 is test (the figures in docs/RESULTS.md); the rest
trains. The rule is fixed so every run, tool and session sees the same split.
"""

from __future__ import annotations

import re

_SCENE = re.compile(r"^scene(\d{4})_\d{2}$")

VALIDATION_DIGIT = 7
TEST_DIGIT = 3


def split_of(scan_id: str) -> str:
    """'train', 'validation' or 'test' for a ScanNet scan id; other ids (synthetic, 3RScan) are 'train'."""
    m = _SCENE.match(scan_id)
    if not m:
        return "train"
    digit = int(m.group(1)) % 10
    if digit == VALIDATION_DIGIT:
        return "validation"
    if digit == TEST_DIGIT:
        return "test"
    return "train"


def select(scan_ids, split: str) -> list[str]:
    """The sorted scan ids of one split ('train', 'validation', 'test' or 'all')."""
    if split not in ("train", "validation", "test", "all"):
        raise ValueError(f"unknown split {split!r}; choose train, validation, test or all")
    return sorted(s for s in scan_ids if split == "all" or split_of(s) == split)
