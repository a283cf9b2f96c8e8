"""`sgalign` client commands against a real server: multi-file uploads and their error paths, graph poses,
--timeout checks, and fragment files larger than the default limits."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from sgalign_client.cli import main as sgalign
from sgalign_client.commands.output import message_to_dict
from sgalign_client.fragment import DEFAULT_LIMITS, Box, Fragment, Limits, Node
from sgalign_client.io.fragment_file import write_fragment

from map_fixtures import make_fragment, make_room, running_server, sqlite_settings


def _cli(capsys, server, *argv: str) -> tuple[int, str, str]:  # noqa: ANN001
    code = sgalign(["--server", server.target, "--timeout", "20", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def _edit(path, change) -> None:  # noqa: ANN001 - rewrite a fragment file's JSON
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))


def test_upload_reads_every_file_before_storing_any(server, tmp_path, capsys) -> None:  # noqa: ANN001
    room = make_room(0)
    good = write_fragment(make_fragment(room, range(0, 5), prefix="a"), tmp_path / "good.json")
    bad = write_fragment(make_fragment(room, range(5, 8), prefix="b"), tmp_path / "badedge.json")
    _edit(bad, lambda d: d["edges"][0].update(target="b"))
    code, out, err = _cli(capsys, server, "upload", str(good), str(bad), "--map", "cli", "--session", "multi")
    assert code == 2 and out == ""
    assert err.strip() == "sgalign upload: error: edges[0].target: unknown node id 'b'"
    assert server.client.list_fragments("cli") == []  # good.json was not stored either


@pytest.mark.parametrize("as_json", [False, True])
def test_upload_prints_what_was_stored_before_a_failure(server, tmp_path, capsys, as_json) -> None:  # noqa: ANN001
    room = make_room(0)
    files = [write_fragment(make_fragment(room, range(i * 5, i * 5 + 5), seed=i, prefix=p), tmp_path / f"{p}.json")
             for i, p in enumerate("abc")]
    # another fragment already holds b.json's key: the server refuses the second upload
    server.client.upload(make_fragment(room, range(20, 25), prefix="x"), key="run/b.json", map_id="lab",
                         session="robot1")
    code, out, err = _cli(capsys, server, "upload", *map(str, files), "--map", "lab", "--session", "robot1",
                          "--key", "run", *(["--json"] if as_json else []))
    assert code == 2 and err.splitlines()[-1].startswith("sgalign upload: error: ALREADY_EXISTS: ")
    stored = {f.key: f.fragment_id for f in server.client.list_fragments("lab")}
    assert set(stored) == {"run/a.json", "run/b.json"}  # c.json was never sent
    if as_json:
        rows = json.loads(out)
        assert [r["fragment"]["fragment_id"] for r in rows] == [stored["run/a.json"]]
    else:
        lines = out.splitlines()
        assert lines[0].split()[:2] == ["file", "fragment"] and len(lines) == 2
        assert lines[1].split()[:2] == ["a.json", str(stored["run/a.json"])]


def test_negative_box_size_names_its_node(server, tmp_path, capsys) -> None:  # noqa: ANN001
    path = write_fragment(make_fragment(make_room(0), range(0, 5), prefix="n"), tmp_path / "f.json")
    _edit(path, lambda d: d["nodes"][3]["box"].update(size=[-1.0, 1.0, 1.0]))
    code, out, err = _cli(capsys, server, "upload", str(path), "--map", "lab", "--session", "robot1")
    assert code == 2 and err.strip() == 'sgalign upload: error: nodes["n3"].box.size: must not be negative'


def test_graph_json_has_the_fragment_poses(server, tmp_path, capsys) -> None:  # noqa: ANN001
    room = make_room(0)
    for i, members in enumerate((range(0, 18), range(10, 30))):
        server.client.upload(make_fragment(room, members, seed=i + 1, prefix="ab"[i]), key=f"k{i}")
    out = tmp_path / "map.json"
    code, _, err = _cli(capsys, server, "graph", "--map", "lab", "--format", "json", "--out", str(out))
    assert code == 0, err
    poses = json.loads(out.read_text())["poses"]
    expected = [message_to_dict(p) for p in server.client.unified_graph("lab").poses]
    assert poses == expected and len(poses) == 2
    assert all(len(p["transform"]["matrix"]) == 16 and p["in_map_frame"] for p in poses)


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf", "soon"])
def test_timeout_must_be_positive_and_finite(server, capsys, value) -> None:  # noqa: ANN001
    with pytest.raises(SystemExit) as e:  # argparse refuses it before any call
        sgalign(["--server", server.target, "--timeout", value, "fragments", "--maps"])
    assert e.value.code == 2 and "argument --timeout: " in capsys.readouterr().err


def _big_fragment(n: int) -> Fragment:
    nodes = tuple(Node(id=f"n{i}", box=Box(center=np.array([i * 0.1, 0.0, 0.5]), size=np.ones(3)),
                       caption=f"box number {i}") for i in range(n))
    return Fragment(nodes=nodes, map_id="big", session="r1", limits=Limits(max_nodes=n))


def test_upload_leaves_size_limits_to_the_server(tmp_path, baseline_encoder, capsys) -> None:  # noqa: ANN001
    path = write_fragment(_big_fragment(2500), tmp_path / "big.json")
    roomy = sqlite_settings(tmp_path / "roomy", limits=dataclasses.replace(DEFAULT_LIMITS, max_nodes=3000))
    with running_server(roomy, baseline_encoder) as server:
        code, out, err = _cli(capsys, server, "upload", str(path), "--map", "big", "--session", "r1", "--json")
        assert code == 0, err
        assert len(json.loads(out)[0]["node_ids"]) == 2500
    with running_server(sqlite_settings(tmp_path / "default"), baseline_encoder) as server:
        code, out, err = _cli(capsys, server, "upload", str(path), "--map", "big", "--session", "r1")
        assert code == 2 and out == ""
        assert err.strip() == ("sgalign upload: error: RESOURCE_EXHAUSTED: "
                               "nodes: 2500 nodes exceed the limit of 2000")
