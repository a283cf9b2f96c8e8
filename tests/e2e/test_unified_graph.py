"""The fused global map through a real server: poses in the upload reply, merged clusters, deletion,
restart on the same data, fused points, concurrent uploads to one map."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from map_fixtures import make_fragment, make_room, running_server, sqlite_settings
from sgalign_client.geometry import invert, yaw_transform


def _truth_pose(seed: int) -> np.ndarray:
    """make_fragment's frame: T_fragment_from_room for a given seed (same draw as the fixture)."""
    rng = np.random.default_rng(1000 + seed)
    return yaw_transform(float(rng.uniform(-np.pi, np.pi)), rng.uniform(-2, 2, 3) * [1, 1, 0])


def _matrix(pose) -> np.ndarray:  # noqa: ANN001 - a pb.FragmentPose
    return np.asarray(pose.transform.matrix, dtype=np.float64).reshape(4, 4)


def _clusters(graph) -> set[frozenset[str]]:  # noqa: ANN001
    return {frozenset(m.node_key for m in n.members) for n in graph.nodes}


def test_upload_returns_poses_and_the_graph_merges_the_shared_objects(server) -> None:  # noqa: ANN001
    room, c = make_room(0), server.client
    a = c.upload(make_fragment(room, range(0, 18), session="robot1", seed=1, prefix="a", key="a"))
    b = c.upload(make_fragment(room, range(10, 30), session="robot2", seed=2, prefix="b", key="b"))
    lone = c.upload(make_fragment(make_room(9), range(0, 12), session="robot3", seed=3, prefix="z", key="z"))
    assert a.pose.in_map_frame and np.allclose(_matrix(a.pose), np.eye(4))  # the first fragment anchors the map
    assert b.pose.in_map_frame and b.pose.component == 0
    truth = _truth_pose(1) @ invert(_truth_pose(2))  # T_a_from_b = T_a_from_room @ T_room_from_b
    assert np.linalg.norm(_matrix(b.pose)[:3, 3] - truth[:3, 3]) < 0.05
    assert not lone.pose.in_map_frame and lone.pose.component == 1  # another room: its own component
    again = c.upload(make_fragment(room, range(10, 30), session="robot2", seed=2, prefix="b", key="b"))
    assert not again.created and np.allclose(_matrix(again.pose), _matrix(b.pose))  # idempotent, same pose

    graph = c.unified_graph("lab", include_points=True)
    assert graph.merged and len(graph.nodes) == 18 + 20 + 12 - 8
    shared = {frozenset({f"a{k}", f"b{k - 10}"}) for k in range(10, 18)}
    assert shared <= _clusters(graph)  # objects 10..17 fused across the two robots
    assert {p.fragment_id for p in graph.poses} == {a.fragment.fragment_id, b.fragment.fragment_id,
                                                    lone.fragment.fragment_id}
    fused = next(n for n in graph.nodes if len(n.members) == 2)
    assert fused.component == 0 and fused.points.num_points > 0
    xyz = np.frombuffer(fused.points.xyz, dtype="<f4").reshape(-1, 3)
    centre = np.asarray(fused.box.center)
    assert np.all(np.abs(xyz.mean(axis=0) - centre) < np.asarray(fused.box.size))  # points sit in the fused box
    assert {n.component for n in graph.nodes if n.members[0].session == "robot3"} == {1}


def test_deleting_a_fragment_rebuilds_the_clusters(server) -> None:  # noqa: ANN001
    room, c = make_room(0), server.client
    a = c.upload(make_fragment(room, range(0, 18), session="robot1", seed=1, prefix="a", key="a"))
    c.upload(make_fragment(room, range(10, 30), session="robot2", seed=2, prefix="b", key="b"))
    assert len(c.unified_graph("lab").nodes) == 30
    c.delete_fragment(a.fragment.fragment_id)
    graph = c.unified_graph("lab")
    assert len(graph.nodes) == 20 and all(len(n.members) == 1 for n in graph.nodes)
    assert [p.in_map_frame for p in graph.poses] == [True]  # b anchors what is left
    c.delete_session("lab", "robot2")
    c.upload(make_fragment(room, range(5, 25), session="robot4", seed=4, prefix="d", key="d"))
    assert len(c.unified_graph("lab").nodes) == 20


def test_restart_on_the_same_data_gives_the_same_unified_graph(tmp_path, baseline_encoder) -> None:  # noqa: ANN001
    room = make_room(0)
    settings = sqlite_settings(tmp_path / "data")
    with running_server(settings, baseline_encoder) as r:
        for k, (members, seed) in enumerate([(range(0, 18), 1), (range(10, 30), 2), (range(20, 30), 5)]):
            r.client.upload(make_fragment(room, members, session=f"robot{k}", seed=seed, prefix=f"p{k}_", key=str(k)))
        before = r.client.unified_graph("lab")
    with running_server(settings, baseline_encoder) as r:
        after = r.client.unified_graph("lab")
    assert [(n.cluster_id, sorted(m.node_id for m in n.members)) for n in before.nodes] == \
           [(n.cluster_id, sorted(m.node_id for m in n.members)) for n in after.nodes]
    assert [list(p.transform.matrix) == list(q.transform.matrix) for p, q in zip(before.poses, after.poses)] == [True] * 3


def test_concurrent_uploads_to_one_map_serialise_their_merges(server) -> None:  # noqa: ANN001
    room, c = make_room(0), server.client
    frags = [make_fragment(room, range(k * 5, k * 5 + 15), session=f"robot{k}", seed=10 + k, prefix=f"r{k}_", key=str(k))
             for k in range(4)]
    errors: list[BaseException] = []

    def up(f) -> None:  # noqa: ANN001
        try:
            c.upload(f)
        except BaseException as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=up, args=(f,)) for f in frags]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    graph = c.unified_graph("lab")
    assert all(len({m.fragment_id for m in n.members}) == len(n.members) for n in graph.nodes)
    assert all(p.in_map_frame for p in graph.poses)
    for f in frags:  # the same fragments one after the other into another map: the same clusters
        c.upload(f, map_id="lab2")
    assert _clusters(c.unified_graph("lab2")) == _clusters(graph)
    assert 28 <= len(graph.nodes) <= 30  # objects 0..29 (the baseline may fuse a look-alike pair)


def test_unified_graph_of_an_unknown_map_is_not_found(server) -> None:  # noqa: ANN001
    import grpc

    with pytest.raises(grpc.RpcError) as err:
        server.client.unified_graph("nowhere")
    assert err.value.code() == grpc.StatusCode.NOT_FOUND


def test_graph_command_writes_ply_and_png(server, tmp_path, capsys) -> None:  # noqa: ANN001
    from plyfile import PlyData

    from sgalign_client.cli import main as sgalign

    room, c = make_room(0), server.client
    c.upload(make_fragment(room, range(0, 18), session="robot1", seed=1, prefix="a", key="a"))
    c.upload(make_fragment(room, range(10, 30), session="robot2", seed=2, prefix="b", key="b"))
    ply, png = tmp_path / "map.ply", tmp_path / "map.png"
    assert sgalign(["--server", server.target, "graph", "--map", "lab", "--format", "ply", "--out", str(ply)]) == 0
    assert sgalign(["--server", server.target, "graph", "--map", "lab", "--format", "png", "--out", str(png)]) == 0
    assert "wrote 30 nodes" in capsys.readouterr().out
    graph = c.unified_graph("lab", include_points=True)
    vertex = PlyData.read(str(ply))["vertex"]
    assert len(vertex) == sum(n.points.num_points for n in graph.nodes)
    assert set(np.unique(vertex["node"]).tolist()) == {n.cluster_id for n in graph.nodes}
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
