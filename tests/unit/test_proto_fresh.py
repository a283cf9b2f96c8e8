"""The checked-in generated code must match the .proto files (regenerate with `make proto`)."""

from __future__ import annotations

import subprocess
import sys

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_generated_code_is_fresh() -> None:
    result = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "gen_proto.py"), "--check"],
        capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 0, result.stdout + result.stderr


def test_map_service_declares_every_rpc() -> None:
    from sgalign.v1 import map_service_pb2

    methods = {m.name for m in map_service_pb2.DESCRIPTOR.services_by_name["MapService"].methods}
    assert methods == {
        "UploadFragment", "UploadFragmentStream", "MatchNodes", "ScoreOverlap", "AlignFragments",
        "GetUnifiedGraph", "ListMaps", "ListSessions", "ListFragments", "GetFragment",
        "DeleteFragment", "DeleteSession",
    }
