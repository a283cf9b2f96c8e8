"""Server settings reject non-finite and out-of-range floats, naming the option."""

from __future__ import annotations

import subprocess
import sys

import pytest

from sgalign_server.cli import build_parser
from sgalign_server.service.settings import Settings


def _settings(argv: list[str], env: dict[str, str]) -> Settings:
    return Settings.from_args(build_parser().parse_args(["serve", *argv]), env)


@pytest.mark.parametrize("argv, env, message", [
    (["--overlap-threshold", "nan"], {}, "--overlap-threshold: must be finite, got nan"),
    (["--overlap-threshold", "inf"], {}, "--overlap-threshold: must be finite, got inf"),
    (["--overlap-threshold=-inf"], {}, "--overlap-threshold: must be finite, got -inf"),
    (["--overlap-threshold", "1.5"], {}, r"--overlap-threshold: must lie in \[-1, 1\], got 1.5"),
    (["--overlap-threshold", "-1.01"], {}, r"--overlap-threshold: must lie in \[-1, 1\], got -1.01"),
    (["--follow-interval-ms", "nan"], {}, "--follow-interval-ms: must be finite, got nan"),
    (["--follow-interval-ms", "inf"], {}, "--follow-interval-ms: must be finite, got inf"),
    (["--follow-interval-ms", "-1"], {}, "--follow-interval-ms: must be >= 0, got -1.0"),
    ([], {"SGALIGN_FOLLOW_INTERVAL_MS": "nan"}, "--follow-interval-ms: must be finite, got nan"),
    ([], {"SGALIGN_FOLLOW_INTERVAL_MS": "soon"}, "--follow-interval-ms: must be a number, got 'soon'"),
])
def test_bad_floats_are_named(argv: list[str], env: dict[str, str], message: str) -> None:
    with pytest.raises(ValueError, match=f"^{message}$"):
        _settings(argv, env)


def test_good_floats_pass() -> None:
    assert _settings([], {}).overlap_threshold is None
    assert _settings(["--overlap-threshold", "-1"], {}).overlap_threshold == -1
    assert _settings(["--overlap-threshold", "0.35"], {}).overlap_threshold == 0.35
    assert _settings(["--follow-interval-ms", "0"], {}).follow_interval_s == 0
    assert _settings([], {"SGALIGN_FOLLOW_INTERVAL_MS": "250"}).follow_interval_s == 0.25
    assert _settings([], {}).follow_interval_s == 0.15


def test_serve_reports_a_non_finite_threshold_like_argparse(tmp_path) -> None:  # noqa: ANN001
    done = subprocess.run([sys.executable, "-m", "sgalign_server.cli", "serve", "--overlap-threshold", "nan",
                           "--data-dir", str(tmp_path), "--port", "0"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().splitlines()[-1] == "sgalign-server serve: error: --overlap-threshold: must be finite, got nan"
