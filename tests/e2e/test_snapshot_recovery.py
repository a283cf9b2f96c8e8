"""Through `sgalign-server serve`: a corrupted or missing index snapshot at start is detected,
logged, and the index rebuilt from the store, which then answers as before."""

from __future__ import annotations

import pytest

from sgalign_client.client import MapClient
from sgalign_server.serve_process import ServeProcess
from sgalign_server.workload import synthetic_fragment


def _matches(target: str, ids: list[str]) -> list:
    with MapClient(target, timeout=20) as c:
        return [[(r.node_key, [(m.node_id, round(m.similarity, 5)) for m in r.matches]) for r in c.match(i, top_k=3).nodes]
                for i in ids]


@pytest.mark.timeout(90)
def test_corrupted_and_missing_snapshot_are_rebuilt(tmp_path) -> None:
    data, log = tmp_path / "data", tmp_path / "serve.log"
    with ServeProcess(data, log_path=log) as s, MapClient(s.target, timeout=20) as c:
        ids = [c.upload(synthetic_fragment(i, map_id="lab", session="r", key=f"k{i}")).fragment.fragment_id
               for i in range(4)]
        expected = _matches(s.target, ids)
    snapshot = data / "index.faiss"
    raw = bytearray(snapshot.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    snapshot.write_bytes(bytes(raw))
    start = len(log.read_text())
    with ServeProcess(data, log_path=log) as s:
        assert _matches(s.target, ids) == expected
    text = log.read_text()[start:]
    assert "rebuilding the index from the store" in text and "index rebuilt from the store: 32 vectors" in text
    assert snapshot.read_bytes() != bytes(raw)  # the rebuilt index was saved
    snapshot.unlink()
    start = len(log.read_text())
    with ServeProcess(data, log_path=log) as s:
        assert _matches(s.target, ids) == expected
    assert f"rebuilding the index from the store: no snapshot at {snapshot}" in log.read_text()[start:]
