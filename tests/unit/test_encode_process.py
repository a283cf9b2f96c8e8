"""The encoder in a child process (service/encode_process.py): the same embeddings as in process
(concurrent calls too), errors and a dead child handled, a server that uses it and stops it."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from sgalign_client.fragment import Fragment
from sgalign_server.service.encode_process import ProcessEncoder

from processes import wait_gone


def _fragments(n: int, modalities: str = "PSTR") -> list[Fragment]:
    from sgalign_server.data.synthetic import generate_scene

    return [generate_scene(s, n_objects=(8, 14)).with_modalities(modalities).replace(map_id="m", session="s")
            for s in range(n)]


@pytest.fixture(scope="module")
def baseline_process():
    enc = ProcessEncoder("baseline", 1)
    yield enc
    enc.close()


def test_baseline_in_a_child_equals_in_process(baseline_process: ProcessEncoder) -> None:
    from sgalign_server.matching.baseline import BaselineEncoder

    local = BaselineEncoder()
    assert (baseline_process.name, baseline_process.version, baseline_process.dim) == (local.name, local.version, local.dim)
    frags = _fragments(4)
    for f in frags:
        got = baseline_process.encode(f)
        assert got.dtype == np.float32 and got.shape == (len(f.nodes), local.dim)
        np.testing.assert_array_equal(got, local.encode(f))
    # submitted at once (queued in the child's socket): the same vectors
    futures = [baseline_process.submit(f) for f in frags * 4]
    for f, fut in zip(frags * 4, futures):
        np.testing.assert_array_equal(fut.result(timeout=60), local.encode(f))


def test_errors_come_back_and_a_dead_child_is_replaced(baseline_process: ProcessEncoder) -> None:
    f = _fragments(1)[0]
    before = baseline_process.pids
    os.kill(before[0], signal.SIGKILL)
    deadline = time.monotonic() + 10
    while baseline_process._children[0].alive and time.monotonic() < deadline:
        time.sleep(0.01)
    assert baseline_process.encode(f).shape[0] == len(f.nodes)  # started again
    assert baseline_process.pids != before


def test_a_model_that_does_not_load_is_named() -> None:
    with pytest.raises(RuntimeError, match="could not start"):
        ProcessEncoder("/nonexistent/weights.pt", 1)


def _shipped() -> bool:
    from sgalign_server.model.encoder import shipped_weights_path

    return shipped_weights_path().is_file()


@pytest.mark.skipif(not _shipped(), reason="no shipped weights")
def test_shipped_model_in_a_child_equals_one_at_a_time_in_process() -> None:
    """The learned model, cold text caches on both sides: calls in flight together are encoded
    one fragment at a time in the child, exactly as in process. (Batching their strings in one
    text call, ``encode_many``, would not be: bf16 packed text moves them by ~1e-4, checked too.)"""
    import torch

    from sgalign_server.service.app import load_model

    torch.set_num_threads(1)
    local = load_model("")
    frags = _fragments(6, "PMSTR")
    one_at_a_time = [local.encode(f) for f in frags]
    enc = ProcessEncoder("", 1)
    try:
        assert enc.version == local.version and enc.dim == local.dim
        futures = [enc.submit(f) for f in frags]  # all in flight at once
        for want, fut in zip(one_at_a_time, futures):
            np.testing.assert_allclose(fut.result(timeout=120), want, rtol=0, atol=1e-6)
    finally:
        enc.close()
    local.text.clear()
    batched = local.encode_many(frags)
    worst = max(float(np.abs(a - b).max()) for a, b in zip(batched, one_at_a_time))
    assert worst < 5e-3  # close, but not the same vectors: why the child does not micro-batch
    print(f"encode_many over {len(frags)} fragments vs one at a time: max |diff| {worst:.2e}")


def test_server_encodes_in_a_child_and_stops_it(tmp_path: Path) -> None:
    from sgalign_server.service.app import create_server
    from sgalign_server.service.settings import Settings

    server, _ = create_server(Settings(data_dir=tmp_path / "d", port=0, model="baseline", encode_processes=1))
    try:
        enc = server.maps.encoder
        assert getattr(enc, "out_of_process", False)
        pids = enc.pids
        f = _fragments(1)[0].replace(key="k1")
        first = server.maps.upload(f)
        again = server.maps.upload(f)  # a replay: the same stored fragment
        assert first.created and not again.created
        assert again.fragment.fragment_id == first.fragment.fragment_id
    finally:
        server.stop(0)
    for pid in pids:  # the child is gone with the server
        wait_gone(pid, "encoder process")


def test_a_packed_fragment_unpacks_to_the_same_values_and_nothing_else_unpacks():
    import pickle

    from sgalign_server.maps import deserialized, packed, serialized, unpacked

    f = _fragments(1, "PMSTR")[0]
    back = unpacked(packed(f))
    assert back == f and back == deserialized(serialized(f))  # what the store would give back, too
    for a, b in zip(back.nodes, f.nodes):
        if a.points is not None:
            assert a.points.dtype == b.points.dtype and np.array_equal(a.points, b.points)
    with pytest.raises(TypeError, match="packed Fragment"):
        unpacked(pickle.dumps({"not": "a fragment"}))
