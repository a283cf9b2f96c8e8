"""One end-to-end run with the shipped learned model (skipped, with the reason, until its weights exist)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from map_fixtures import make_fragment, make_room, running_server, sqlite_settings


def _shipped_weights() -> Path:
    """Where the shipped checkpoint lies, found without importing torch (which takes seconds)."""
    spec = importlib.util.find_spec("sgalign_server.model")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("the learned model package sgalign_server.model is not installed")
    return Path(list(spec.submodule_search_locations)[0]) / "weights" / "sgaligner_pp.pt"


def test_server_with_the_shipped_model(tmp_path) -> None:
    if not _shipped_weights().is_file():
        pytest.skip(f"no shipped weights at {_shipped_weights()}")
    from sgalign_server.service.app import load_model

    encoder = load_model("")  # what `serve` loads by default
    assert encoder.name != "baseline"
    assert load_model("shipped").version == encoder.version  # `serve --model shipped`, as `evaluate` takes it
    settings = sqlite_settings(tmp_path / "data", model="")
    room = make_room(0)
    with running_server(settings, encoder) as r:
        a = r.client.upload(make_fragment(room, range(0, 20), session="r1", seed=1, prefix="a"))
        r.client.upload(make_fragment(make_room(8), range(0, 20), session="r3", seed=3, prefix="c"))
        b = r.client.upload(make_fragment(room, range(10, 30), session="r2", seed=2, prefix="b"))
        assert a.fragment.model_version == encoder.version
        assert b.overlaps[0].fragment_id == a.fragment.fragment_id
        rows = r.client.match(b.fragment.fragment_id, map_id="lab", top_k=1).nodes
        hits = sum(row.matches[0].node_key == f"a{10 + k}" for k, row in enumerate(rows[:10]))
        assert hits >= 5  # the shared objects mostly find their partner first


def test_the_overlap_answer_is_the_merge_verdict(tmp_path) -> None:
    """With the shipped model the server's overlap question takes the learned merge verdict: a
    fragment of another room with look-alike furniture (the demo's robot4; the evidence rules said
    it overlaps robot1 there, and the merge refused the link) is said to overlap nothing, in the
    upload's summary and in ScoreOverlap, while the slabs of one room side by side do."""
    if not _shipped_weights().is_file():
        pytest.skip(f"no shipped weights at {_shipped_weights()}")
    import numpy as np

    from sgalign_server.data.scenarios import cut_scenario
    from sgalign_server.data.synthetic import generate_scene
    from sgalign_server.service.app import load_model

    rng = np.random.default_rng(7)
    frags = list(cut_scenario(generate_scene(7), 3, rng).fragments)
    stranger = cut_scenario(generate_scene(1007), 2, rng, sessions=("robot4", "robot5")).fragments[0]
    encoder = load_model("")
    with running_server(sqlite_settings(tmp_path / "data", model=""), encoder) as r:
        ids = [r.client.upload(f, map_id="lab").fragment.fragment_id for f in frags]
        reply = r.client.upload(stranger, map_id="lab")
        assert reply.overlaps and not any(o.overlaps for o in reply.overlaps)
        asked = r.client.overlap(reply.fragment.fragment_id, map_id="lab").results
        assert {o.fragment_id for o in asked} >= set(ids) and not any(o.overlaps for o in asked)
        side_by_side = {o.fragment_id: o.overlaps for o in r.client.overlap(ids[1], map_id="lab").results}
        assert side_by_side[ids[0]] and side_by_side[ids[2]]
        # a pair below the verdict's score gate (0.4) is still registered when AlignFragments asks
        low = r.client.align(reply.fragment.fragment_id, ids[1])
        assert low.alignment_score < 0.4 and low.HasField("registration") and not low.overlaps
