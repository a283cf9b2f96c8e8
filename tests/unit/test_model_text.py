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
    exact = TextEncoder(precision="fp32")
    exact._model, exact._tokenizer = text._model, text._tokenizer
    cos = (fast.embed(strings) * exact.embed(strings)).sum(axis=1)
    assert np.all(cos > 0.999)
    with pytest.raises(ValueError, match="precision"):
        TextEncoder(precision="int4")


def _hf_padded(enc: TextEncoder, texts: list[str]) -> np.ndarray:
    """The plain transformers path: padded batch, last_hidden_state, mean over the attention mask."""
    import torch

    enc._load()
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=enc.precision == "bf16"):
        tok = enc._tokenizer(texts, padding=True, truncation=True, max_length=128, return_tensors="pt")
        hidden = enc._model(**tok).last_hidden_state.float()
    mask = tok["attention_mask"].unsqueeze(-1).float()
    pooled = (hidden * mask).sum(1) / mask.sum(1)
    return torch.nn.functional.normalize(pooled, dim=1).numpy()


STRINGS = ["a", "the chair", "a brown wooden chair next to the table near the window",
           "it is the lamp on the desk, to the left of the monitor " * 12]  # the last one is truncated at 128


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_packed_forward_equals_the_padded_transformers_forward(precision):
    enc = TextEncoder(precision=precision)
    ref = _hf_padded(enc, STRINGS)
    got = enc._forward(STRINGS)
    if precision == "fp32":
        assert np.abs(got - ref).max() < 1e-5  # the same layers on the real tokens only
    else:  # bfloat16 activations: a product over other rows may round one way or the other
        assert (got * ref).sum(axis=1).min() >= 0.9999


def test_bf16_linear_copy_is_exactly_autocast():
    import torch

    from sgalign_server.model.text_encoder import bf16_linear_copy, packed_bert_mean

    enc = TextEncoder(precision="fp32")
    enc._load()
    ids = enc._tokenizer(STRINGS, truncation=True, max_length=128)["input_ids"]
    fast = bf16_linear_copy(enc._model)
    assert fast.embeddings.word_embeddings.weight is enc._model.embeddings.word_embeddings.weight  # shared
    assert enc._model.encoder.layer[0].intermediate.dense.weight.dtype == torch.float32  # original untouched
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        assert torch.equal(packed_bert_mean(fast, ids), packed_bert_mean(enc._model, ids))


def test_precision_auto_resolves_and_bf16_embeds_within_1e_4_of_fp32(monkeypatch):
    from sgalign_server.model.text_encoder import native_bf16, resolve_precision

    monkeypatch.delenv("SGALIGN_TEXT_PRECISION", raising=False)
    assert resolve_precision(None) == resolve_precision("auto") == ("bf16" if native_bf16() else "fp32")
    monkeypatch.setenv("SGALIGN_TEXT_PRECISION", "fp32")
    assert TextEncoder().precision == "fp32"
    from sgalign_server.bench_encode import benchmark_fragment
    from sgalign_server.model.features import fragment_strings

    strings = sorted(set(fragment_strings(benchmark_fragment())))
    cos = (TextEncoder(precision="bf16").embed(strings) * TextEncoder(precision="fp32").embed(strings)).sum(axis=1)
    assert cos.min() >= 0.9999
