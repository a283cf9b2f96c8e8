"""Shared fixtures. Real data is read from ../shared/data (or $SGALIGN_DATA); tests that need it
skip with a clear reason when it is absent. Nothing of it is ever copied into the repository."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest

from shared_data import DATA, REPO, data_path  # noqa: F401 - re-exported for fixtures


@pytest.fixture
def shared_data() -> Path:
    return data_path()


@pytest.fixture(autouse=True)
def _seed() -> None:
    random.seed(0)
    np.random.seed(0)
