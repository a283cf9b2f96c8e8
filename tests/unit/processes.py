"""Test helper: wait for a child process of the server to be gone."""

from __future__ import annotations

import os
import time


def wait_gone(pid: int, what: str, timeout_s: float = 10.0) -> None:
    """Return once process ``pid`` no longer exists; AssertionError naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)
    raise AssertionError(f"{what} {pid} still runs")
