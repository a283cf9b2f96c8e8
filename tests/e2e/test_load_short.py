"""A short mixed load (4 clients, 5 s) against `sgalign-server serve` in its own process: every
RPC of the mix is called and none fails. benchmarks/load_mixed.py is the 16-client, 60 s run."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

from sgalign_server.serve_process import ServeProcess

_BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "load_mixed.py"


def _load_mixed():  # noqa: ANN202
    spec = importlib.util.spec_from_file_location("load_mixed", _BENCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("load_mixed", module)
    spec.loader.exec_module(module)
    return module


@pytest.mark.timeout(90)
def test_short_mixed_load_has_no_errors(tmp_path) -> None:
    with ServeProcess(tmp_path / "data", workers=8) as server:
        result = _load_mixed().run_load(server.target, clients=4, seconds=5, seed=1)
    assert result["errors"] == []
    assert all(n > 0 for n in result["calls"].values()), result["calls"]
