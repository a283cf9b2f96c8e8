"""`sgalign graph` exports and `--max-message-bytes` against a real server: spark-dsg and PLY keep the
map frame (component 0) only, JSON every component, '-' for stdout, PNG whatever the file name, and
fragments over the server's unary limit streamed."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sgalign_client.cli import main as sgalign
from sgalign_client.io.fragment_file import write_fragment

from map_fixtures import make_fragment, make_room, running_server, sqlite_settings

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _cli(capsys, server, *argv: str) -> tuple[int, str, str]:  # noqa: ANN001
    code = sgalign(["--server", server.target, "--timeout", "20", *argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def two_components(server):  # noqa: ANN001, ANN201 - 30 objects in the map frame, 12 in a room of their own
    room, c = make_room(0), server.client
    c.upload(make_fragment(room, range(0, 18), session="robot1", seed=1, prefix="a", key="a"))
    c.upload(make_fragment(room, range(10, 30), session="robot2", seed=2, prefix="b", key="b"))
    lone = c.upload(make_fragment(make_room(9), range(0, 12), session="robot3", seed=3, prefix="z", key="z"))
    assert lone.pose.component == 1
    graph = c.unified_graph("lab", include_points=True)
    assert sorted(sum(n.component == k for n in graph.nodes) for k in (0, 1)) == [12, 30]
    return graph


LEFT_OUT = "12 nodes of other components left out (not yet registered to the map frame)"


def test_spark_dsg_exports_the_map_frame_only(server, two_components, tmp_path, capsys) -> None:  # noqa: ANN001
    import spark_dsg as dsg

    path = tmp_path / "map.json"
    code, out, err = _cli(capsys, server, "graph", "--map", "lab", "--format", "spark-dsg", "--out", str(path))
    assert code == 0, err
    assert out.startswith("wrote 30 nodes and ") and LEFT_OUT in out
    assert dsg.DynamicSceneGraph.load(str(path)).num_nodes() == 30


def test_ply_exports_the_map_frame_only(server, two_components, tmp_path, capsys) -> None:  # noqa: ANN001
    from plyfile import PlyData

    path = tmp_path / "map.ply"
    code, out, err = _cli(capsys, server, "graph", "--map", "lab", "--format", "ply", "--out", str(path))
    assert code == 0, err
    shown = [n for n in two_components.nodes if n.component == 0]
    points = sum(n.points.num_points for n in shown)
    vertex = PlyData.read(str(path))["vertex"]
    assert len(vertex) == points and set(np.unique(vertex["node"]).tolist()) == {n.cluster_id for n in shown}
    assert out.startswith(f"wrote {points} points (30 nodes) of map 'lab' to {path}") and LEFT_OUT in out


def test_json_keeps_every_component(server, two_components, tmp_path, capsys) -> None:  # noqa: ANN001
    path = tmp_path / "map.json"
    code, out, err = _cli(capsys, server, "graph", "--map", "lab", "--out", str(path))
    assert code == 0, err
    nodes = json.loads(path.read_text())["nodes"]
    assert sorted(n["component"] for n in nodes) == [0] * 30 + [1] * 12
    assert "left out" not in out


def test_png_title_counts_the_nodes_drawn(server, two_components, tmp_path, capsys) -> None:  # noqa: ANN001
    from PIL import Image

    path = tmp_path / "map.png"
    code, out, err = _cli(capsys, server, "graph", "--map", "lab", "--format", "png", "--out", str(path))
    assert code == 0, err
    assert out.startswith(f"wrote 30 nodes of map 'lab' to {path}") and LEFT_OUT in out
    merged = sum(n.component == 0 and len(n.members) > 1 for n in two_components.nodes)
    with Image.open(path) as img:
        assert img.text["Title"] == f"map lab: 30 objects, {merged} merged across fragments"


@pytest.mark.parametrize("name", ["pic.pdf", "mapimg"])
def test_png_is_written_to_the_name_given(server, two_components, tmp_path, capsys, name) -> None:  # noqa: ANN001
    path = tmp_path / name
    code, out, err = _cli(capsys, server, "graph", "--map", "lab", "--format", "png", "--out", str(path))
    assert code == 0, err
    assert f" to {path};" in out and sorted(p.name for p in tmp_path.iterdir()) == sorted(["data", name])
    assert path.read_bytes()[:8] == PNG_MAGIC


@pytest.mark.parametrize("fmt", ["ply", "png"])
def test_ply_and_png_stream_to_stdout(server, two_components, tmp_path, capsysbinary, monkeypatch,
                                     fmt) -> None:  # noqa: ANN001
    monkeypatch.chdir(tmp_path)  # where a file named '-' would land
    code = sgalign(["--server", server.target, "graph", "--map", "lab", "--format", fmt, "--out", "-"])
    out, err = capsysbinary.readouterr()
    assert code == 0, err
    path = tmp_path / f"map.{fmt}"
    assert sgalign(["--server", server.target, "graph", "--map", "lab", "--format", fmt, "--out", str(path)]) == 0
    if fmt == "ply":
        assert out == path.read_bytes()
    else:
        assert out[:8] == PNG_MAGIC and len(out) > 1000
    points = sum(n.points.num_points for n in two_components.nodes if n.component == 0)
    what = f"{points} points (30 nodes)" if fmt == "ply" else "30 nodes"
    assert err.decode() == f"wrote {what} of map 'lab' to stdout; {LEFT_OUT}\n" and not (tmp_path / "-").exists()


def test_spark_dsg_to_stdout_is_refused(server, two_components, capsys) -> None:  # noqa: ANN001
    with pytest.raises(SystemExit) as e:
        sgalign(["--server", server.target, "graph", "--map", "lab", "--format", "spark-dsg", "--out", "-"])
    err = capsys.readouterr().err
    assert e.value.code == 2
    assert "sgalign graph: error: argument --out: spark-dsg needs a .json file name, not '-'" in err


def test_ply_of_a_box_only_map_counts_its_points(server, tmp_path, capsys) -> None:  # noqa: ANN001
    fragment = make_fragment(make_room(0), range(0, 10), key="boxes")
    server.client.upload(fragment.replace(nodes=tuple(n.replace(points=None, colors=None) for n in fragment.nodes)))
    path = tmp_path / "boxes.ply"
    code, out, err = _cli(capsys, server, "graph", "--map", "lab", "--format", "ply", "--out", str(path))
    assert code == 0, err
    assert out.strip() == f"wrote 0 points (10 nodes) of map 'lab' to {path}"


def _points_fragment():  # noqa: ANN202 - about 1 MB serialized
    return make_fragment(make_room(3, n=10, points=7000), range(10), key="dense")


def test_max_message_bytes_streams_what_the_server_would_refuse(tmp_path, baseline_encoder, capsys,
                                                               monkeypatch) -> None:  # noqa: ANN001
    path = write_fragment(_points_fragment(), tmp_path / "dense.json")
    with running_server(sqlite_settings(tmp_path / "d", max_message_bytes=200_000), baseline_encoder) as server:
        upload = ("upload", str(path), "--map", "lab", "--session", "robot1")
        code, out, err = _cli(capsys, server, *upload)
        assert code == 2 and err.startswith("sgalign upload: error: RESOURCE_EXHAUSTED")
        code, out, err = _cli(capsys, server, "--max-message-bytes", "200000", *upload, "--key", "flag")
        assert code == 0, err
        monkeypatch.setenv("SGALIGN_MAX_MESSAGE_BYTES", "200000")
        code, out, err = _cli(capsys, server, *upload, "--key", "env")
        assert code == 0, err
        assert sorted(f.key for f in server.client.list_fragments("lab")) == ["env", "flag"]


@pytest.mark.parametrize("value", ["0", "-5", "1mb"])
def test_max_message_bytes_must_be_a_positive_integer(capsys, value) -> None:  # noqa: ANN001
    with pytest.raises(SystemExit) as e:
        sgalign(["--max-message-bytes", value, "fragments", "--maps"])
    assert e.value.code == 2 and "argument --max-message-bytes: " in capsys.readouterr().err
