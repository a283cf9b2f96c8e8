"""Encoder runtime and memory per node by modality set (issue 3, results table 6).

The fragment of the issue's speed goal: 30 object nodes of a generated room, each with exactly
``points`` object points (512 by default) and its mesh (sampled to the model's ``m_points``, 512 in the shipped model),
a caption, three referrals (30 captions, 90 referrals in all) and the room's structure edges.
Each modality set keeps only its modalities. Times are medians over ``runs`` calls of
``encoder.encode`` (featurization + network, everything a server upload pays) after warm-up, with
torch on ``threads`` threads; a "cold" text cache is cleared before every call. Sets with M are
timed with the encoder's mesh cache (M PointNet features keyed by the mesh's bytes) cleared
before every call ("mesh cold": every mesh sampled and encoded, the figure to compare) and, as a
separate row, with it holding the fragment's meshes ("mesh warm": the same meshes uploaded again).
Memory per node: the bytes a stored node occupies (its row's arrays and strings plus the
float32 embedding) and the bytes of its network inputs.
"""

from __future__ import annotations

import gc
import statistics
import time
from dataclasses import dataclass

import numpy as np

from sgalign_client.fragment import Fragment, Node

MODALITY_SETS: tuple[str, ...] = ("P", "P+M", "P+M+S", "P+M+S+T", "P+M+S+T+R", "S+T+R", "T")


@dataclass(frozen=True)
class EncodeTiming:
    modalities: str
    cache: str  # the caches involved: "warm"/"cold" (text), "mesh warm"/"mesh cold", both, or "-"
    median_ms: float
    p90_ms: float
    featurize_ms: float  # median of the numpy part (sampling, canonicalisation, text lookup)
    network_ms: float  # median of the torch forward
    stored_bytes_per_node: float
    input_bytes_per_node: float
    text_cache: str = "-"  # "warm", "cold" or "-" (no T/R)
    mesh_cache: str = "-"  # "warm", "cold" or "-" (no M, or an encoder without a mesh cache)


def cache_label(text: str, mesh: str) -> str:
    """The row's cache column: "warm", "cold", "mesh cold", "warm, mesh cold", ... or "-"."""
    parts = ([text] if text != "-" else []) + ([f"mesh {mesh}"] if mesh != "-" else [])
    return ", ".join(parts) or "-"


def benchmark_fragment(n_nodes: int = 30, points: int = 512, seed: int = 0) -> Fragment:
    """A generated room cut to ``n_nodes`` objects, each with exactly ``points`` points."""
    from sgalign_server.data.synthetic import generate_scene

    for s in range(seed, seed + 1000):
        frag = generate_scene(s, n_objects=(n_nodes + 8, n_nodes + 12))
        if len(frag.nodes) >= n_nodes:
            break
    else:  # pragma: no cover - the generator always reaches 30 objects within a few seeds
        raise RuntimeError(f"no generated room with {n_nodes} objects")
    rng = np.random.default_rng(seed)
    nodes = []
    for node in frag.nodes[:n_nodes]:
        idx = rng.choice(node.points.shape[0], points, replace=node.points.shape[0] < points)
        nodes.append(node.replace(points=node.points[idx], colors=node.colors[idx], referrals=tuple(node.referrals[:3])))
    keep = {n.id for n in nodes}
    edges = tuple(e for e in frag.edges if e.source in keep and e.target in keep)
    return frag.replace(nodes=tuple(nodes), edges=edges)


def restrict(fragment: Fragment, modalities: str) -> Fragment:
    """The fragment with only the given modalities ("P+M+S"); S keeps boxes and edges."""
    keep = set(modalities.split("+"))
    nodes = []
    for n in fragment.nodes:
        nodes.append(Node(id=n.id, label=n.label,
                          points=n.points if "P" in keep else None, colors=n.colors if "P" in keep else None,
                          mesh=n.mesh if "M" in keep else None, caption=n.caption if "T" in keep else None,
                          referrals=n.referrals if "R" in keep else (), box=n.box if "S" in keep else None))
    return fragment.replace(nodes=tuple(nodes), edges=fragment.edges if "S" in keep else ())


def stored_bytes(fragment: Fragment, dim: int) -> float:
    """Mean bytes per node of what the store keeps: array blobs, strings, and the embedding."""
    from sgalign_server.store.codec import node_values

    total = 0
    for i, n in enumerate(fragment.nodes):
        row = node_values(n, 0, i)
        total += sum(len(v) for v in row.values() if isinstance(v, (bytes, str)))
        total += 4 * dim
    return total / max(len(fragment.nodes), 1)


def input_bytes(ft) -> float:  # noqa: ANN001 - FragmentTensors
    import torch

    total = sum(v.numel() * v.element_size() for v in ft.__dict__.values() if isinstance(v, torch.Tensor))
    return total / max(ft.n, 1)


def run_benchmark(encoder, modality_sets=MODALITY_SETS, runs: int = 20, warmup: int = 3, threads: int = 2,
                  points: int = 512, cold: bool = True, mesh_warm: bool = True, progress=None) -> list[EncodeTiming]:  # noqa: ANN001
    """One row per modality set and cache state: text warm (and cold when ``cold``), and for sets
    with M, mesh cache cold (and warm when ``mesh_warm``). Times ``encoder.featurize`` and
    ``encoder.forward`` (an :class:`~sgalign_server.model.encoder.SGAlignerEncoder`)."""
    import torch

    torch.set_num_threads(threads)
    base = benchmark_fragment(points=points)
    mesh_cache = getattr(encoder, "mesh_cache", None)
    out: list[EncodeTiming] = []
    for mods in modality_sets:
        frag = restrict(base, mods)
        has_text = "T" in mods or "R" in mods
        texts = ["warm"] + (["cold"] if cold and has_text else []) if has_text else ["-"]
        meshes = (["cold"] + (["warm"] if mesh_warm else [])) if "M" in mods and mesh_cache is not None else ["-"]
        for text_state in texts:
            for mesh_state in meshes:
                total, feat, net = [], [], []
                for r in range(warmup + runs):
                    if text_state == "cold":
                        encoder.text.clear()
                    if mesh_state == "cold":
                        mesh_cache.clear()
                    gc.collect()
                    t0 = time.perf_counter()
                    ft = encoder.featurize([frag])[0]
                    t1 = time.perf_counter()
                    encoder.forward(ft)
                    t2 = time.perf_counter()
                    if r >= warmup:
                        total.append(t2 - t0), feat.append(t1 - t0), net.append(t2 - t1)
                total.sort()
                row = EncodeTiming(mods, cache_label(text_state, mesh_state), 1000 * statistics.median(total),
                                   1000 * total[int(0.9 * (len(total) - 1))], 1000 * statistics.median(feat),
                                   1000 * statistics.median(net), stored_bytes(frag, encoder.dim), input_bytes(ft),
                                   text_state, mesh_state)
                out.append(row)
                if progress is not None:
                    progress(row)
    return out
