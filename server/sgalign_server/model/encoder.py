"""The FragmentEncoder the service uses: Fragment -> float32 (N, D) L2-normalised joint embeddings."""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from sgalign_client.fragment import Fragment
from sgalign_server.model.checkpoint import load_checkpoint
from sgalign_server.model.features import FragmentTensors, MeshFeatureCache, featurize_many
from sgalign_server.model.text_encoder import TextEncoder

SHIPPED_WEIGHTS = "sgaligner_pp.pt"


def shipped_weights_path() -> Path:
    """The checkpoint inside the package (model/weights/)."""
    return Path(str(resources.files("sgalign_server.model").joinpath("weights", SHIPPED_WEIGHTS)))


def resolve_device(device: str | torch.device) -> torch.device:
    d = torch.device(device)
    if d.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("device: CUDA was asked for but is not available")
    return d


class SGAlignerEncoder:
    """Implements :class:`sgalign_server.encoding.FragmentEncoder` with a trained network.

    Args:
        model: SGAligner++ or the SGAligner baseline (eval mode). config: its ModelConfig.
        version: the checkpoint content hash. text: the frozen text encoder (created if None).
        mesh_cache_size: meshes whose M PointNet features are kept, keyed by the mesh's bytes
            (:class:`MeshFeatureCache`; 0 turns it off; SGAligner++ only, the baseline has no M).
    """

    def __init__(self, model: torch.nn.Module, config, version: str, device: str | torch.device = "cpu",
                 text: TextEncoder | None = None, meta: dict | None = None, mesh_cache_size: int = 4096):
        self.device = resolve_device(device)
        self.model = model.to(self.device).eval()
        self.config = config
        self.version = version
        self.name = config.architecture
        self.dim = int(config.dim)
        self.meta = dict(meta or {})
        self.p_points: int | None = None  # P points per object; None = the config's (evaluate --points)
        self.text = text or TextEncoder(device=str(self.device), cache_size=config.text_cache_size)
        uses_m = hasattr(self.model, "point_m") and "M" in config.modalities
        self.mesh_cache = MeshFeatureCache(mesh_cache_size) if uses_m and mesh_cache_size > 0 else None

    def featurize(self, fragments: Sequence[Fragment]) -> list[FragmentTensors]:
        """The network inputs of each fragment (all strings in one text call; cached meshes not sampled)."""
        return featurize_many(list(fragments), self.config, self.text, p_points=self.p_points,
                              mesh_cache=self.mesh_cache)

    @torch.inference_mode()
    def forward(self, ft: FragmentTensors) -> np.ndarray:
        """float32 (N, D) joint embeddings of one featurized fragment; the M features computed here
        go into the mesh cache."""
        if ft.n == 0:
            return np.zeros((0, self.dim), dtype=np.float32)
        ft = ft.to(self.device)
        if ft.m_pooled is not None and ft.m_todo is not None and ft.m_todo.numel():
            new = self.model.point_m(ft.m_points, ft.m_logr)  # (Nm', W + 1)
            ft.m_pooled = ft.m_pooled.index_put((ft.m_todo,), new)
            rows = new.float().cpu().numpy()
            for r, v in zip(ft.m_todo.tolist(), rows):
                self.mesh_cache.put(ft.m_keys[r], v)  # type: ignore[union-attr]
            ft.m_todo = ft.m_todo[:0]
        res = self.model(ft)
        return res["joint"].float().cpu().numpy().astype(np.float32)

    def encode_many(self, fragments: Sequence[Fragment]) -> list[np.ndarray]:
        return [self.forward(ft) for ft in self.featurize(fragments)]

    def encode(self, fragment: Fragment) -> np.ndarray:
        return self.encode_many([fragment])[0]

    def warm_up(self) -> bool:
        """Encode a small generated room with every modality once, so that the first real call
        does not pay the lazy set-up of torch's kernels and the text model (about 0.6 s on this
        project's CPU, against 0.1 s for the call itself). Only on an encoder that has encoded
        nothing yet (empty caches), and its caches are emptied again afterwards: no later
        embedding can depend on it. Returns whether it ran."""
        if len(self.text) or (self.mesh_cache is not None and len(self.mesh_cache)):
            return False
        from sgalign_server.data.synthetic import generate_scene

        self.encode(generate_scene(0, n_objects=(4, 5)))
        self.text.clear()
        if self.mesh_cache is not None:
            self.mesh_cache.clear()
        return True


def load_encoder(path: str | Path | None = None, device: str = "cpu") -> SGAlignerEncoder:
    """The encoder of a checkpoint; ``None`` loads the weights shipped in the package."""
    p = shipped_weights_path() if path is None else Path(path)
    model, config, meta, digest = load_checkpoint(p, device="cpu")
    return SGAlignerEncoder(model, config, version=digest[:16], device=device, meta=meta)
