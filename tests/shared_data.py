"""Where the real data is: ../shared/data beside the repository, or $SGALIGN_DATA.

Tests that need it call :func:`data_path`, which skips the test with a clear reason when the
data is absent. Nothing of it is ever copied into the repository."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("SGALIGN_DATA", REPO.parent / "shared" / "data"))


def data_path(*parts: str) -> Path:
    """Path under the shared data folder, or skip the test with the reason."""
    p = DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real data not available: {p} is absent (set SGALIGN_DATA to the shared data folder)")
    return p
