"""The frozen text encoder: offline MiniLM, mean pooling, one batched pass per call, LRU cache."""

from __future__ import annotations

import numpy as np
import pytest

from sgalign_server.model.text_encoder import TEXT_DIM, TextEncoder, load_disk_cache, save_disk_cache
from torch_threads import one_torch_thread  # noqa: F401 - autouse fixture


@pytest.fixture(scope="module")
def text() -> TextEncoder:
    return TextEncoder(device="cpu", cache_size=4)


def test_embeddings_are_unit_and_semantic(text):
    v = text.embed(["a wooden chair", "a wooden seat", "the ceiling light"])
    assert v.shape == (3, TEXT_DIM) and v.dtype == np.float32
    assert np.allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-5)
    assert v[0] @ v[1] > v[0] @ v[2]
    assert text.embed([]).shape == (0, TEXT_DIM)


def test_batching_does_not_change_vectors_and_cache_skips_the_model(text):
    alone = text._forward(["a red sofa next to the window"])[0]
    batch = text._forward(["x", "a red sofa next to the window", "a much longer sentence about a lamp on a desk"])[1]
    assert np.allclose(alone, batch, atol=1e-5)
    enc = TextEncoder(cache_size=16)
    enc._model, enc._tokenizer = text._model, text._tokenizer
    enc.embed(["one", "two", "three"])
    assert enc.forward_calls == 1  # all misses in one forward pass
    enc.embed(["two", "one"])
    assert enc.forward_calls == 1  # all cached


def test_lru_evicts_the_oldest(text):
    enc = TextEncoder(cache_size=2)
    enc._model, enc._tokenizer = text._model, text._tokenizer
    enc.embed(["a"])
    enc.embed(["b"])
    enc.embed(["a"])  # refresh a
    enc.embed(["c"])  # evicts b
    assert len(enc) == 2 and "b" not in enc._cache and "a" in enc._cache


def test_disk_cache_round_trip(tmp_path):
    vecs = np.random.default_rng(0).normal(size=(2, TEXT_DIM)).astype(np.float32)
    save_disk_cache(tmp_path / "c.npz", ["a chair", "ein Stuhl"], vecs)
    texts, back = load_disk_cache(tmp_path / "c.npz")
    assert texts == ["a chair", "ein Stuhl"] and np.array_equal(back, vecs)
    assert load_disk_cache(tmp_path / "missing.npz")[0] == []


def test_bf16_precision_stays_close_to_fp32(text):
    from sgalign_server.model.text_encoder import TextEncoder

    strings = ["a brown wooden chair next to the table", "the lamp on the desk", "a white wall"]
    fast = TextEncoder(precision="bf16")
    cos = (fast.embed(strings) * text.embed(strings)).sum(axis=1)
    assert np.all(cos > 0.999)
    with pytest.raises(ValueError, match="precision"):
        TextEncoder(precision="int4")
