"""Fragment -> the tensors every encoder reads (numpy work done once per fragment).

Rows are nodes in ``fragment.nodes`` order; each modality keeps the positions of the nodes that
carry it (``*_index``) and its inputs for those nodes only. Text is embedded by the frozen text
encoder here, all strings of all given fragments in one batched call.
"""

from __future__ import annotations

import hashlib
import zlib
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from sgalign_client.fragment import Fragment, Mesh
from sgalign_server.model.config import MODALITY_ORDER, ModelConfig
from sgalign_server.model.lru import LRUCache
from sgalign_server.model.point_encoder import (CONTEXT_DIM, POINT_CHANNELS, context_features,
                                                farthest_point_sample_batch, fragment_floor, point_features_batch,
                                                sample_mesh_surfaces)
from sgalign_server.model.structure_encoder import relation_bucket, structure_inputs
from sgalign_server.model.text_encoder import TEXT_DIM, TextEncoder

ATTRIBUTE_BUCKETS = 64  # hashed caption/attribute words (the SGAligner baseline's attribute vector)


@dataclass
class FragmentTensors:
    """Model inputs of one fragment (N nodes). Shapes in the field comments; float32 unless int64/bool."""

    n: int
    mask: torch.Tensor  # bool (N, 5): node has P, M, S, T, R
    p_index: torch.Tensor  # int64 (Np,)
    p_points: torch.Tensor  # (Np, Kp, 7) canonical xyz, rgb, colour flag
    p_logr: torch.Tensor  # (Np,) log radius
    m_index: torch.Tensor  # int64 (Nm,)
    m_points: torch.Tensor  # (Nm, Km, 7)
    m_logr: torch.Tensor  # (Nm,)
    s_index: torch.Tensor  # int64 (Ns,)
    s_feat: torch.Tensor  # (Ns, Fs) rigid-invariant box features
    edge_index: torch.Tensor  # int64 (2, E) rows of s_feat, both directions
    edge_attr: torch.Tensor  # (E, Fe)
    t_index: torch.Tensor  # int64 (Nt,)
    t_emb: torch.Tensor  # (Nt, 384) caption embeddings
    r_index: torch.Tensor  # int64 (Nr,)
    r_emb: torch.Tensor  # (Nr, 384) mean referral embeddings
    # the SGAligner baseline's inputs (zeros for SGAligner++, which reads none of them)
    s_centroid: torch.Tensor  # (Ns, 3) box centre minus the fragment's mean
    rel_count: torch.Tensor  # (N, 2B) relation-type counts out/in
    attr_count: torch.Tensor  # (N, 64) hashed caption-word counts (the baseline's attribute vector)
    # With a mesh cache (see :class:`MeshFeatureCache`): the M PointNet's pooled features already
    # known, and which rows of m_index still need the PointNet (m_points / m_logr hold those only).
    m_pooled: torch.Tensor | None = None  # (Nm, W + 1) pooled M features; rows in m_todo not yet filled
    m_todo: torch.Tensor | None = None  # int64 (Nm',) rows of m_index whose inputs are m_points
    m_keys: tuple[bytes, ...] | None = None  # (Nm,) content keys of the meshes (mesh_key)
    # With ModelConfig.point_context: the objects' place under gravity (point_encoder.context_features)
    p_ctx: torch.Tensor | None = None  # (Np, CONTEXT_DIM)
    m_ctx: torch.Tensor | None = None  # (Nm, CONTEXT_DIM)

    def to(self, device: torch.device | str) -> "FragmentTensors":
        return FragmentTensors(**{k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in self.__dict__.items()})


def mesh_key(mesh: Mesh, k: int, yaw_canonical: bool) -> bytes:
    """A content key of a mesh's M input: the same vertex and face bytes (and the same sample
    count and canonicalisation) give the same samples, hence the same PointNet features."""
    h = hashlib.blake2b(digest_size=16)
    for a in (mesh.vertices, mesh.faces):
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape};".encode())
        h.update(memoryview(a).cast("B"))
    h.update(f"k={int(k)};yaw={bool(yaw_canonical)}".encode())
    return h.digest()


class MeshFeatureCache(LRUCache):
    """LRU cache of the M PointNet's pooled features (float32 (W + 1,)) keyed by :func:`mesh_key`.

    CAD meshes repeat across objects and uploads; a hit skips the surface sampling, the
    canonicalisation and the PointNet of that mesh. It belongs to one encoder (one set of
    weights): the values are that network's features. Thread-safe."""

    def __init__(self, size: int = 4096):
        super().__init__(size)


def _words(text: str) -> list[str]:
    return [w for w in "".join(c.lower() if c.isalnum() else " " for c in text).split() if len(w) > 2]


def fragment_strings(fragment: Fragment) -> list[str]:
    """Every caption and referral of a fragment (what the text encoder must embed)."""
    out: list[str] = []
    for n in fragment.nodes:
        if n.caption is not None:
            out.append(n.caption)
        out.extend(n.referrals)
    return out


def featurize(fragment: Fragment, cfg: ModelConfig, text_vectors: dict[str, np.ndarray],
              p_points: int | None = None, m_points: int | None = None,
              mesh_cache: MeshFeatureCache | None = None) -> FragmentTensors:
    """The tensors of one fragment; ``text_vectors`` maps every string of it to its embedding.

    With ``mesh_cache`` the meshes it holds are not sampled: their pooled M features go to
    ``m_pooled`` and only the others (rows ``m_todo``) get ``m_points``."""
    nodes = fragment.nodes
    n = len(nodes)
    kp, km = p_points or cfg.p_points, m_points or cfg.m_points
    mask = np.zeros((n, len(MODALITY_ORDER)), dtype=bool)
    p_idx, p_pts, p_lr, m_idx, m_pts, m_lr = [], [], [], [], [], []
    t_idx, t_emb, r_idx, r_emb = [], [], [], []
    p_idx = [i for i, node in enumerate(nodes) if node.points is not None and node.points.shape[0] > 0]
    if p_idx:
        samples = farthest_point_sample_batch([nodes[i].points for i in p_idx], kp, cfg.fps_presample)
        xyz = np.stack([nodes[i].points[idx] for i, idx in zip(p_idx, samples)])
        p_pts, p_lr = point_features_batch(xyz, None, cfg.yaw_canonical)
        if cfg.use_color:
            for r, (i, idx) in enumerate(zip(p_idx, samples)):
                if nodes[i].colors is not None:
                    p_pts[r, :, 3:6] = nodes[i].colors[idx].astype(np.float32) / 255.0
                    p_pts[r, :, 6] = 1.0
    m_idx = [i for i, node in enumerate(nodes) if node.mesh is not None]
    m_keys, m_pooled, m_todo = None, None, list(range(len(m_idx)))
    if m_idx and mesh_cache is not None:
        m_keys = tuple(mesh_key(nodes[i].mesh, km, cfg.yaw_canonical) for i in m_idx)
        known = [mesh_cache.get(key) for key in m_keys]
        m_pooled = np.zeros((len(m_idx), cfg.point_widths[-1] + 1), dtype=np.float32)  # PointNet.out_dim
        for r, v in enumerate(known):
            if v is not None:
                m_pooled[r] = v
        m_todo = [r for r, v in enumerate(known) if v is None]
    if m_todo:
        surfaces = sample_mesh_surfaces([(nodes[m_idx[r]].mesh.vertices, nodes[m_idx[r]].mesh.faces) for r in m_todo], km)
        m_pts, m_lr = point_features_batch(surfaces, None, cfg.yaw_canonical)
    p_ctx = m_ctx = None
    if cfg.point_context:
        floor = fragment_floor(nodes)
        # P: the sampled points (farthest point sampling keeps the extremes); M: the mesh's vertices
        p_ctx = context_features(list(xyz), floor) if p_idx else np.zeros((0, CONTEXT_DIM), np.float32)
        m_ctx = context_features([nodes[i].mesh.vertices for i in m_idx], floor)
    for i, node in enumerate(nodes):
        if node.caption is not None:
            t_idx.append(i), t_emb.append(text_vectors[node.caption])
        if node.referrals:
            r_idx.append(i), r_emb.append(np.mean([text_vectors[r] for r in node.referrals], axis=0))
    s_index, s_feat, edge_index, edge_attr = structure_inputs(fragment, cfg.knn, cfg.relation_buckets, cfg.use_layout_color)
    for col, idx in ((0, p_idx), (1, m_idx), (2, s_index), (3, t_idx), (4, r_idx)):
        mask[np.asarray(idx, dtype=np.int64), col] = True
    # SGAligner baseline inputs (SGAligner++ reads none of them: zeros of the same shapes)
    b = cfg.relation_buckets
    rel = np.zeros((n, 2 * b), dtype=np.float32)
    attr = np.zeros((n, ATTRIBUTE_BUCKETS), dtype=np.float32)
    s_centroid = np.zeros((len(s_index), 3))
    if cfg.architecture != "sgaligner++":
        centers = np.stack([nodes[i].box.center for i in s_index]) if len(s_index) else np.zeros((0, 3))
        s_centroid = centers - centers.mean(axis=0) if len(s_index) else centers
        pos = {node.id: i for i, node in enumerate(nodes)}
        for e in fragment.edges:
            k = relation_bucket(e.relation, b)
            rel[pos[e.source], k] += 1
            rel[pos[e.target], b + k] += 1
        for i, node in enumerate(nodes):
            # caption words only: free attributes may hold frame-dependent values (e.g. "centroid")
            for w in _words(node.caption or ""):
                attr[i, zlib.crc32(w.encode()) % ATTRIBUTE_BUCKETS] += 1
    t = lambda a, dt=torch.float32: torch.as_tensor(np.asarray(a), dtype=dt)  # noqa: E731
    pc = POINT_CHANNELS
    return FragmentTensors(
        n=n, mask=t(mask, torch.bool),
        p_index=t(p_idx, torch.int64), p_points=t(p_pts if len(p_idx) else np.zeros((0, kp, pc))),
        p_logr=t(p_lr), m_index=t(m_idx, torch.int64),
        m_points=t(m_pts if len(m_todo) else np.zeros((0, km, pc))), m_logr=t(m_lr),
        s_index=t(s_index, torch.int64), s_feat=t(s_feat), edge_index=t(edge_index, torch.int64), edge_attr=t(edge_attr),
        t_index=t(t_idx, torch.int64), t_emb=t(np.stack(t_emb) if t_emb else np.zeros((0, TEXT_DIM))),
        r_index=t(r_idx, torch.int64), r_emb=t(np.stack(r_emb) if r_emb else np.zeros((0, TEXT_DIM))),
        s_centroid=t(s_centroid), rel_count=t(rel), attr_count=t(attr),
        m_pooled=None if m_pooled is None else t(m_pooled),
        m_todo=None if m_pooled is None else t(m_todo, torch.int64), m_keys=m_keys,
        p_ctx=None if p_ctx is None else t(p_ctx), m_ctx=None if m_ctx is None else t(m_ctx),
    )


def featurize_many(fragments: Sequence[Fragment], cfg: ModelConfig, text: TextEncoder | None,
                   p_points: int | None = None, m_points: int | None = None,
                   mesh_cache: MeshFeatureCache | None = None) -> list[FragmentTensors]:
    """Featurize several fragments, embedding all their strings in one batched text call."""
    strings = sorted({s for f in fragments for s in fragment_strings(f)})
    if strings and text is None:
        raise ValueError("fragments carry captions or referrals but no text encoder was given")
    vecs = text.embed(strings) if strings else np.zeros((0, TEXT_DIM), np.float32)
    table = dict(zip(strings, vecs))
    return [featurize(f, cfg, table, p_points, m_points, mesh_cache) for f in fragments]
