"""Shared fixtures. Real data is read from ../shared/data (or $SGALIGN_DATA); tests that need it
skip with a clear reason when it is absent. Nothing of it is ever copied into the repository."""

from __future__ import annotations

import os
import random
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("SGALIGN_DATA", REPO.parent / "shared" / "data"))


def data_path(*parts: str) -> Path:
    """Path under the shared data folder, or skip the test with the reason."""
    p = DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real data not available: {p} is absent (set SGALIGN_DATA to the shared data folder)")
    return p


@pytest.fixture
def shared_data() -> Path:
    return data_path()


@pytest.fixture(autouse=True)
def _seed() -> None:
    random.seed(0)
    np.random.seed(0)
