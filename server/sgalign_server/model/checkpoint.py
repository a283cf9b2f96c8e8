"""Checkpoints: the config beside the weights, a format version and a content hash.

File layout (``torch.save`` of plain dicts/tensors, loadable with ``weights_only=True``):
``{"format": "sgalign-model", "format_version": 1, "config": ModelConfig dict,
"state_dict": {name: tensor}, "meta": {...}}``. The content hash is sha256 over the canonical JSON
of the config and every tensor's name, dtype, shape and bytes, in sorted name order; it is the
model ``version`` stored with every embedding.
"""

from __future__ import annotations

import hashlib
import json
import pickle
from pathlib import Path

import torch
from torch import nn

from sgalign_server.model.config import ModelConfig

FORMAT = "sgalign-model"
FORMAT_VERSION = 1


def content_hash(config: ModelConfig, state_dict: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    h.update(json.dumps(config.to_dict(), sort_keys=True).encode())
    for name in sorted(state_dict):
        t = state_dict[name].detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}".encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.float().numpy().tobytes())
    return h.hexdigest()


def build_model(config: ModelConfig) -> nn.Module:
    """The network a config describes (SGAligner++ or the SGAligner baseline)."""
    if config.architecture == "sgaligner++":
        from sgalign_server.model.network import SGAlignerPP

        return SGAlignerPP(config)
    if config.architecture == "sgaligner":
        from sgalign_server.model.sgaligner import SGAlignerBaseline

        return SGAlignerBaseline(config)
    raise ValueError(f"config.architecture: unknown {config.architecture!r} (sgaligner++ or sgaligner)")


def save_checkpoint(path: str | Path, model: nn.Module, config: ModelConfig, meta: dict | None = None) -> str:
    """Write the weights (float32, CPU) with their config; returns the content hash."""
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    digest = content_hash(config, state)
    payload = {"format": FORMAT, "format_version": FORMAT_VERSION, "config": config.to_dict(),
               "state_dict": state, "meta": dict(meta or {}), "content_hash": digest}
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(p)
    return digest


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> tuple[nn.Module, ModelConfig, dict, str]:
    """(model in eval mode on ``device``, its config, its meta, its content hash); checks format and hash."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"model checkpoint not found: {p}")
    payload = _read_payload(p)
    if payload.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{p}: format_version {payload.get('format_version')} is not supported (expected {FORMAT_VERSION})")
    try:
        config = ModelConfig.from_dict(payload["config"])
        state = payload["state_dict"]
        digest = content_hash(config, state)
    except (KeyError, TypeError, AttributeError) as e:
        raise ValueError(f"{p}: not a readable sgalign model checkpoint ({type(e).__name__}: {e})") from None
    if payload.get("content_hash") not in (None, digest):
        raise ValueError(f"{p}: content hash mismatch (file corrupt or edited)")
    model = build_model(config)
    model.load_state_dict(state)
    model.to(device).eval()
    return model, config, dict(payload.get("meta") or {}), digest


def _read_payload(p: Path) -> dict:
    """The checkpoint's dict; what is not one (a folder, an empty or foreign file, another pickle)
    is a ValueError naming the file."""
    try:
        payload = torch.load(p, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, EOFError, OSError, RuntimeError, KeyError, ValueError, AttributeError) as e:
        if isinstance(e, pickle.UnpicklingError):  # torch's advice (weights_only=False) is wrong for a foreign file
            reason = "the weights-only unpickler refused it: not a file of plain tensors"
        else:
            reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ValueError(f"{p}: not a readable sgalign model checkpoint ({reason[:200]})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{p}: not an sgalign model checkpoint")
    return payload


def update_meta(path: str | Path, updates: dict) -> dict:
    """Merge ``updates`` into a checkpoint's meta in place (atomic rewrite); the weights, and so
    the content hash (the model version), are unchanged. Returns the new meta."""
    p = Path(path)
    payload = _read_payload(p)
    meta = dict(payload.get("meta") or {})
    meta.update(updates)
    payload["meta"] = meta
    tmp = p.with_name(p.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(p)
    return meta
