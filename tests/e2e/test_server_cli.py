"""The `sgalign` client commands against a real server, and `sgalign-server serve` as a process."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from sgalign_client.cli import main as sgalign
from sgalign_client.io.fragment_file import write_fragment

from map_fixtures import make_fragment, make_room


def _run(capsys, server, *argv: str) -> str:  # noqa: ANN001
    code = sgalign(["--server", server.target, "--timeout", "20", *argv])
    out, err = capsys.readouterr()
    assert code == 0, err
    return out


def test_client_commands(server, tmp_path, capsys) -> None:  # noqa: ANN001
    room = make_room(0)
    files = [write_fragment(make_fragment(room, range(0, 18), seed=1, prefix="a"), tmp_path / "a.json"),
             write_fragment(make_fragment(room, range(10, 30), seed=2, prefix="b"), tmp_path / "b.json")]
    up = json.loads(_run(capsys, server, "upload", *map(str, files), "--map", "lab", "--session", "robot1",
                         "--key", "run1", "--json"))
    assert [u["created"] for u in up] == [True, True] and up[1]["overlaps"][0]["overlaps"] is True
    assert isinstance(up[0]["node_ids"][0], int)
    table = _run(capsys, server, "upload", str(files[0]), "--map", "lab", "--session", "robot1", "--key", "run1/a.json")
    assert table.splitlines()[0].split()[:3] == ["file", "fragment", "nodes"] and " no " in table  # not created again
    listed = json.loads(_run(capsys, server, "fragments", "--map", "lab", "--json"))
    assert [f["key"] for f in listed] == ["run1/a.json", "run1/b.json"]
    assert "run1/b.json" in _run(capsys, server, "fragments", "--map", "lab")
    assert json.loads(_run(capsys, server, "fragments", "--maps", "--json"))[0]["num_nodes"] == 38

    query = write_fragment(make_fragment(room, range(12, 15), seed=5, prefix="q"), tmp_path / "q.json")
    matched = json.loads(_run(capsys, server, "match", str(query), "--map", "lab", "--top-k", "2", "--json"))
    assert [len(r["matches"]) for r in matched["nodes"]] == [2, 2, 2]
    assert "similarity" in _run(capsys, server, "match", "--fragment", "1", "--map", "lab")
    overlap = json.loads(_run(capsys, server, "overlap", str(files[1]), "--map", "lab", "--json"))
    best = overlap["results"][0]
    assert best["overlaps"] is True and len(best["registration"]["transform"]["matrix"]) == 16
    assert "yaw" in _run(capsys, server, "overlap", str(files[1]), "--map", "lab")
    assert "alignment score" in _run(capsys, server, "align", "2", "1")
    out = tmp_path / "map.json"
    _run(capsys, server, "graph", "--map", "lab", "--format", "json", "--out", str(out))
    graph = json.loads(out.read_text())
    # 38 stored nodes; the fragments share objects 10..17 (merged) and the 7 edges between them
    assert graph["merged"] is True and len(graph["nodes"]) == 30 and len(graph["edges"]) == 17 + 19 - 7
    dsg_file = tmp_path / "map_dsg.json"
    assert "30 nodes" in _run(capsys, server, "graph", "--map", "lab", "--format", "spark-dsg", "--out", str(dsg_file))
    import spark_dsg

    assert spark_dsg.DynamicSceneGraph.load(str(dsg_file)).num_nodes() == 30
    assert json.loads(_run(capsys, server, "delete", "--fragment", "1", "--json")) == {"deleted": ["1"]}
    assert "deleted 1 fragment(s): 2" in _run(capsys, server, "delete", "--session", "robot1", "--map", "lab")

    code = sgalign(["--server", server.target, "delete", "--fragment", "1"])
    assert code == 2 and capsys.readouterr().err.strip() == "sgalign delete: error: NOT_FOUND: fragment_id: no fragment 1"


def test_client_counts_must_be_positive(server, tmp_path, capsys) -> None:  # noqa: ANN001
    query = write_fragment(make_fragment(make_room(0), range(0, 3), seed=5, prefix="q"), tmp_path / "q.json")
    for argv, flag in ((["match", str(query), "--top-k", "0"], "--top-k"),
                       (["overlap", str(query), "--max-results", "-2"], "--max-results"),
                       (["graph", "--map", "lab", "--out", str(tmp_path / "g.json"), "--page-size", "x"], "--page-size")):
        try:
            sgalign(["--server", server.target, *argv])
        except SystemExit as e:  # argparse refuses it before any call
            assert e.code == 2
        else:
            raise AssertionError(f"{argv} was accepted")
        assert f"argument {flag}: " in capsys.readouterr().err


def test_client_stops_quietly_when_its_reader_goes_away(server, tmp_path) -> None:  # noqa: ANN001
    """`sgalign match ... | head -1`: the closed pipe ends the command with status 141 and no error text."""
    query = write_fragment(make_fragment(make_room(0), range(0, 3), seed=5, prefix="q"), tmp_path / "q.json")
    proc = subprocess.Popen([sys.executable, "-m", "sgalign_client.cli", "--server", server.target, "match",
                             str(query), "--map", "lab"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # before the command writes its first line: every write meets a closed pipe
    err = proc.stderr.read()
    assert proc.wait(timeout=60) == 141 and err == b""


def test_serve_process_starts_serves_and_drains(tmp_path) -> None:
    env = dict(os.environ, SGALIGN_DATA_DIR=str(tmp_path / "data"), SGALIGN_PORT="0")
    proc = subprocess.Popen([sys.executable, "-m", "sgalign_server.cli", "serve", "--model", "baseline"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stdout.readline()
        assert line.startswith("sgalign-server listening on 127.0.0.1:"), proc.stderr.read() if proc.poll() else line
        target = line.split()[-1]
        with grpc.insecure_channel(target) as ch:
            status = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(), timeout=10).status
            assert status == health_pb2.HealthCheckResponse.SERVING
        proc.send_signal(signal.SIGTERM)
        try:  # read both pipes while waiting: a full pipe can never hold the server up
            _, logs = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, logs = proc.communicate()
            raise AssertionError(f"the server did not stop within 30 s of SIGTERM; its log:\n{logs}") from None
        assert proc.returncode == 0, logs
        assert '"method": "Check"' not in logs  # health checks are not MapService requests
        assert "baseline" in logs and "stopped" in logs
        assert (tmp_path / "data" / "sgalign.db").exists() and (tmp_path / "data" / "index.faiss").exists()
    finally:
        if proc.poll() is None:
            proc.kill()
