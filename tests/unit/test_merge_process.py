"""The map merge in a child process (merge_process.py): the same poses, overlap summaries and
unified graph as the in-process MapMerger, deletions and replays followed, a dead child replaced."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np

from sgalign_client.fragment import Fragment
from sgalign_client.geometry import transform_fragment, yaw_transform

from processes import wait_gone


def _fragments(n: int) -> list[Fragment]:
    from sgalign_server.data.synthetic import generate_scene

    rng = np.random.default_rng(0)
    rooms = [generate_scene(s, n_objects=(10, 14)).with_modalities("PSTR") for s in range(2)]
    out = []
    for i in range(n):
        room = rooms[i % 2]
        keep = room.nodes[(i // 2) % 3:][:9]  # overlapping pieces of each room
        ids = {k.id for k in keep}
        piece = room.replace(nodes=keep, edges=tuple(e for e in room.edges if e.source in ids and e.target in ids))
        T = yaw_transform(float(rng.uniform(-np.pi, np.pi)), [*rng.uniform(-3, 3, 2), 0.0])
        out.append(transform_fragment(T, piece).replace(map_id="m", session=f"r{i % 3}", key=f"k{i}"))
    return out


def _run(tmp: Path, merge_process: int) -> tuple[list, list, list]:
    from sgalign_server.service.app import create_server
    from sgalign_server.service.settings import Settings

    server, _ = create_server(Settings(data_dir=tmp, port=0, model="baseline", merge_process=merge_process))
    try:
        maps = server.maps
        assert bool(getattr(maps.merger, "out_of_process", False)) == bool(merge_process)
        frags = _fragments(8)
        uploads = []
        for f in frags:
            r = maps.upload(f)
            uploads.append((r.pose.transform.tobytes(), r.pose.component, r.pose.in_map_frame,
                            tuple((o.fragment.fragment_id, o.alignment_score, o.mutual_matches, o.overlaps,
                                   None if o.registration is None else np.asarray(o.registration.T).tobytes())
                                  for o in r.overlaps)))
        replay = maps.upload(frags[3])  # the same key and content: the stored fragment, its pose
        assert not replay.created
        uploads.append((replay.pose.transform.tobytes(), replay.pose.component))
        maps.delete_fragment(str(maps.list_fragments("m")[1].fragment_id))

        def graph() -> list:
            return [(n.cluster_id, n.label, tuple(m.node_id for m in n.members), n.component,
                     np.asarray(n.box.center).tobytes()) for p in maps.unified_graph("m", 7) for n in p.nodes]

        after_delete = graph()
        with_points = [len(p.nodes) for p in maps.unified_graph("m", 1000, include_points=True)]
        return uploads, after_delete, with_points
    finally:
        server.stop(0)


def test_merge_in_a_child_equals_in_process(tmp_path: Path) -> None:
    here = _run(tmp_path / "a", 0)
    child = _run(tmp_path / "b", 1)
    assert child[0] == here[0]  # poses, overlap summaries (scores, verdicts, transforms), the replay
    assert child[1] == here[1]  # the unified graph after a deletion
    assert child[2] == here[2]


def test_a_dead_merge_process_is_replaced_and_rebuilds_from_the_store(tmp_path: Path) -> None:
    from sgalign_server.service.app import create_server
    from sgalign_server.service.settings import Settings

    server, _ = create_server(Settings(data_dir=tmp_path, port=0, model="baseline", merge_process=1))
    try:
        maps = server.maps
        frags = _fragments(4)
        first = [maps.upload(f).pose.transform for f in frags[:3]]
        pid = maps.merger.pid
        os.kill(pid, signal.SIGKILL)
        deadline = time.monotonic() + 10
        while maps.merger._child.alive and time.monotonic() < deadline:
            time.sleep(0.01)
        r = maps.upload(frags[3])  # a new child, the map rebuilt from the store first
        assert maps.merger.pid != pid and r.created
        assert maps.merger.loaded_maps() == ["m"]
        for f, T in zip(frags[:3], first):  # replays: the same poses as before the crash
            np.testing.assert_array_equal(maps.upload(f).pose.transform, T)
        pid = maps.merger.pid
    finally:
        server.stop(0)
    wait_gone(pid, "merge process")  # stop() ended the child


def test_concurrent_uploads_merge_in_the_child_as_one_at_a_time(tmp_path: Path) -> None:
    """Uploads from many threads: the lock only orders their submissions to the child, which
    merges them one by one; the clusters (order independent, global_map.py) equal those of the
    same fragments uploaded one at a time in process, and every upload got its pose."""
    import threading

    from sgalign_server.service.app import create_server
    from sgalign_server.service.settings import Settings

    frags = _fragments(10)

    def clusters(maps) -> list:  # noqa: ANN001
        return sorted(tuple(sorted(m.node_id for m in n.members)) for p in maps.unified_graph("m", 1000) for n in p.nodes)

    server, _ = create_server(Settings(data_dir=tmp_path / "seq", port=0, model="baseline"))
    try:
        for f in frags:
            server.maps.upload(f)
        want = clusters(server.maps)
        ids = [s.fragment_id for s in server.maps.list_fragments("m")]
    finally:
        server.stop(0)
    server, _ = create_server(Settings(data_dir=tmp_path / "par", port=0, model="baseline", merge_process=1))
    try:
        results, errors = {}, []

        def up(i: int) -> None:
            try:
                results[i] = server.maps.upload(frags[i])
            except BaseException as e:  # noqa: BLE001
                errors.append(e)

        threads = [threading.Thread(target=up, args=(i,)) for i in range(len(frags))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert not errors and len(results) == len(frags)
        assert all(r.pose is not None and r.created for r in results.values())
        # node ids differ between the two stores by the commit order: compare by (fragment key, node key)
        key_of = {}
        for s in server.maps.list_fragments("m"):
            key_of.update({int(n): (s.key, k) for n, k in zip(s.node_ids, s.node_keys)})
        got = sorted(tuple(sorted(key_of[n] for n in c)) for c in clusters(server.maps))
        poses = [(p.fragment_id, p.transform.tobytes(), p.component) for p in next(server.maps.unified_graph("m", 1000)).poses]
    finally:
        server.stop(0)
    # restarted, the child replays the merges in the order they ran (not the commit order): the
    # same poses to the bit and the same clusters
    server, _ = create_server(Settings(data_dir=tmp_path / "par", port=0, model="baseline", merge_process=1))
    try:
        assert [(p.fragment_id, p.transform.tobytes(), p.component)
                for p in next(server.maps.unified_graph("m", 1000)).poses] == poses
        assert server.maps.merger.replayed("m") == len(frags)
        assert sorted(tuple(sorted(key_of[n] for n in c)) for c in clusters(server.maps)) == got
    finally:
        server.stop(0)
    server, _ = create_server(Settings(data_dir=tmp_path / "seq", port=0, model="baseline"))
    try:
        key_of = {}
        for s in server.maps.list_fragments("m"):
            key_of.update({int(n): (s.key, k) for n, k in zip(s.node_ids, s.node_keys)})
        assert sorted(tuple(sorted(key_of[n] for n in c)) for c in want) == got
        assert ids
    finally:
        server.stop(0)


def test_a_restarted_server_warms_its_maps_merge_state_before_the_first_upload(tmp_path: Path) -> None:
    """``warm_merge`` (``serve``'s default): after a restart every stored map's merge state is
    built in the background, in the child or in process, and an upload then merges as into a
    server that built it on first use (the same pose and overlap summary)."""
    import shutil

    from sgalign_server.service.app import create_server
    from sgalign_server.service.settings import Settings

    frags = _fragments(7)
    server, _ = create_server(Settings(data_dir=tmp_path / "a", port=0, model="baseline"))
    try:
        for f in frags[:6]:
            server.maps.upload(f)
    finally:
        server.stop(0)
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    shutil.copytree(tmp_path / "a", tmp_path / "c")

    def restart_and_upload(data: Path, merge_process: int, warm: bool) -> tuple:
        server, _ = create_server(Settings(data_dir=data, port=0, model="baseline", merge_process=merge_process,
                                           warm_merge=warm))
        try:
            server.start()
            if warm:
                deadline = time.monotonic() + 60
                while server.maps.merger.loaded_maps() != ["m"]:
                    assert time.monotonic() < deadline, "the merge state was not warmed"
                    time.sleep(0.05)
                server.warmer.join(60)
            else:
                assert server.warmer is None and server.maps.merger.loaded_maps() == []
            r = server.maps.upload(frags[6])
            assert server.maps.merger.replayed("m") == 6  # built from the merge records: nothing verified again
            return (r.pose.transform.tobytes(), r.pose.component, r.pose.in_map_frame,
                    tuple((o.fragment.fragment_id, o.alignment_score, o.overlaps) for o in r.overlaps))
        finally:
            server.stop(0)

    cold = restart_and_upload(tmp_path / "a", 0, False)
    assert restart_and_upload(tmp_path / "b", 1, True) == cold
    assert restart_and_upload(tmp_path / "c", 0, True) == cold


def test_a_child_logs_to_the_servers_stderr_at_its_level(tmp_path: Path, capfd) -> None:
    """The merge child's log lines (its build progress, a record it could not write) reach the
    server's stderr at the server's level, marked with the process they came from."""
    import logging

    from sgalign_server.service.app import create_server
    from sgalign_server.service.settings import Settings

    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.INFO)
    try:
        server, _ = create_server(Settings(data_dir=tmp_path, port=0, model="baseline", merge_process=1))
        pid = server.maps.merger.pid
        server.stop(0)
    finally:
        root.setLevel(level)
    wait_gone(pid, "merge process")
    assert f"[merge process]: merge process {pid} ready" in capfd.readouterr().err
