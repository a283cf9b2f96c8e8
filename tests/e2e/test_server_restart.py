"""Stop the server, start it on the same data: everything is found, with identical results.
A model version change is refused until `sgalign-server reindex` re-encodes the store."""

from __future__ import annotations

import pytest

from sgalign_server.cli import main as server_main
from sgalign_server.matching.baseline import BaselineEncoder

from map_fixtures import make_fragment, make_room, running_server, sqlite_settings


def _state(client, query_ids):  # noqa: ANN001, ANN202
    """Everything a client can observe, as comparable values."""
    def rows(reply):  # noqa: ANN001, ANN202
        return [(r.node_key, [(m.node_id, m.fragment_id, round(m.similarity, 6)) for m in r.matches]) for r in reply.nodes]

    return {
        "maps": [(m.map_id, m.num_fragments, m.num_nodes) for m in client.list_maps()],
        "fragments": [(f.fragment_id, f.key, f.content_hash, f.num_nodes) for f in client.list_fragments()],
        "matches": [rows(client.match(q, top_k=4)) for q in query_ids],
        "inline": rows(client.match(make_fragment(make_room(0), range(5, 12), seed=9, prefix="q"), map_id="lab")),
        "overlap": [[(o.fragment_id, round(o.alignment_score, 6), o.mutual_matches, o.overlaps)
                     for o in client.overlap(q).results] for q in query_ids],
        "graph": [(n.cluster_id, n.members[0].node_key) for n in client.unified_graph("lab").nodes],
    }


def _fill(client) -> list[str]:  # noqa: ANN001
    room, other = make_room(0), make_room(5)
    ids = [client.upload(make_fragment(room, range(0, 20), session="r1", seed=1, prefix="a", key="a")),
           client.upload(make_fragment(room, range(10, 30), session="r2", seed=2, prefix="b", key="b")),
           client.upload(make_fragment(other, range(0, 25), session="r3", seed=3, prefix="c", key="c")),
           client.upload(make_fragment(other, range(5, 15), map_id="hall", session="r4", seed=4, prefix="d"))]
    client.delete_fragment(client.upload(make_fragment(room, range(3, 9), session="r5", seed=5)).fragment.fragment_id)
    return [r.fragment.fragment_id for r in ids]


def test_restart_finds_everything_with_identical_results(tmp_path, baseline_encoder) -> None:
    settings = sqlite_settings(tmp_path / "data")
    with running_server(settings, baseline_encoder) as r:
        ids = _fill(r.client)
        before = _state(r.client, ids)
    assert settings.snapshot_path.exists()  # saved on the graceful stop
    with running_server(settings, baseline_encoder) as r:  # snapshot + replay
        assert _state(r.client, ids) == before
        assert not r.client.upload(make_fragment(make_room(0), range(0, 20), session="r1", seed=1, prefix="a",
                                                 key="a")).created
        late = r.client.upload(make_fragment(make_room(7), range(8), session="r6", seed=6))
    settings.snapshot_path.unlink()
    with running_server(settings, baseline_encoder) as r:  # no snapshot: rebuilt from the store
        after = _state(r.client, ids)
        assert after["fragments"][:4] == before["fragments"]
        assert after["fragments"][4][0] == late.fragment.fragment_id


def test_snapshot_behind_the_store_is_caught_up(tmp_path, baseline_encoder) -> None:
    settings = sqlite_settings(tmp_path / "data")
    with running_server(settings, baseline_encoder) as r:
        ids = _fill(r.client)
    stale = settings.snapshot_path.read_bytes()
    with running_server(settings, baseline_encoder) as r:
        extra = r.client.upload(make_fragment(make_room(0), range(12, 20), session="r7", seed=8, prefix="e"))
        expected = _state(r.client, ids)
    settings.snapshot_path.write_bytes(stale)  # as if the process died before saving the index
    with running_server(settings, baseline_encoder) as r:
        assert _state(r.client, ids) == expected
        hits = r.client.match(ids[0], map_id="lab", top_k=3, sessions=["r7"])
        assert {m.fragment_id for row in hits.nodes for m in row.matches} == {extra.fragment.fragment_id}


class _OtherVersion(BaselineEncoder):
    """The baseline under another version name: stands for a retrained model."""

    version = "baseline-previous"


def test_model_version_change_needs_reindex(tmp_path, baseline_encoder, capsys) -> None:
    settings = sqlite_settings(tmp_path / "data")
    with running_server(settings, _OtherVersion()) as r:
        ids = _fill(r.client)
    with pytest.raises(RuntimeError, match="reindex"):
        with running_server(settings, baseline_encoder):
            pass
    assert server_main(["reindex", "--data-dir", str(settings.data_dir), "--model", "baseline"]) == 0
    assert "re-encoded 4 fragment(s)" in capsys.readouterr().out
    with running_server(settings, baseline_encoder) as r:
        reindexed = _state(r.client, ids)
    fresh = sqlite_settings(tmp_path / "fresh")
    with running_server(fresh, baseline_encoder) as r:
        assert _fill(r.client) == ids
        assert _state(r.client, ids) == reindexed  # same as encoding with the new version from the start


def test_merge_state_command_counts_and_rebuilds_missing_records(tmp_path, baseline_encoder, capsys) -> None:
    import json

    from sqlalchemy import create_engine, text

    settings = sqlite_settings(tmp_path / "data")
    with running_server(settings, baseline_encoder) as r:
        ids = _fill(r.client)
        before = _state(r.client, ids)
    cmd = ["merge-state", "--data-dir", str(settings.data_dir), "--model", "baseline", "--json"]
    assert server_main(cmd) == 0
    maps = {m["map_id"]: m for m in json.loads(capsys.readouterr().out)["maps"]}
    assert {k: (m["fragments"], m["replayable"]) for k, m in maps.items()} == {"lab": (3, 3), "hall": (1, 1)}
    engine = create_engine(f"sqlite:///{settings.data_dir / 'sgalign.db'}")
    with engine.begin() as conn:  # records lost (a crash before they were written)
        conn.execute(text("DELETE FROM merge_records WHERE fragment_id IN (:a, :b)"), {"a": int(ids[1]), "b": int(ids[2])})
    engine.dispose()
    assert server_main(cmd) == 0
    assert json.loads(capsys.readouterr().out)["maps"][1] == {"map_id": "lab", "fragments": 3, "replayable": 1,
                                                             "to_merge": 2}
    assert server_main(cmd + ["--rebuild"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert all(m["to_merge"] == 0 for m in out["maps"])
    with running_server(settings, baseline_encoder) as r:  # the rebuilt records serve the same map
        assert _state(r.client, ids) == before
        assert r.server.maps.merger.replayed("lab") == 3
