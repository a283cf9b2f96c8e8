"""S: rigid-invariant node features of a fragment's boxes and a two-layer GAT over its edges.

The paper feeds box centroids, which change with the fragment's frame; every feature here is
invariant to a rotation about gravity plus a translation of the whole fragment: the box extent
(horizontal sides sorted), heights above the fragment's floor (its lowest box bottom), the
distances and relative heights of the k nearest boxes and of the edge neighbours, hashed
relation-type counts, and the object's mean colour when the fragment carries one. Edge features
(relation type, direction, distance, relative height) enter the GAT (Velickovic et al., ICLR 2018,
``torch_geometric.nn.GATConv``); its self-loops let nodes without edges embed too.
"""

from __future__ import annotations

import zlib

import numpy as np
import torch
from torch import nn
from torch_geometric.nn import GATConv
from torch_geometric.utils import add_self_loops, remove_self_loops

from sgalign_client.fragment import Fragment, Node

_FAR = 5.0  # metres: the distance used to pad missing neighbours, and the clip of every distance


def relation_bucket(relation: str, buckets: int) -> int:
    """A stable bucket for an open-vocabulary relation string."""
    return zlib.crc32(relation.strip().lower().encode("utf-8")) % buckets


def node_feature_dim(knn: int, buckets: int) -> int:
    return 6 + 3 + 3 * knn + 5 + 2 * buckets + 4


def edge_feature_dim(buckets: int) -> int:
    return buckets + 4


def _mean_color(node: Node) -> np.ndarray | None:
    if node.colors is not None and node.colors.shape[0]:
        return node.colors.astype(np.float64).mean(axis=0) / 255.0
    value = node.attributes.get("rgb")
    if value:
        try:
            rgb = np.array([float(v) for v in value.split(",")], dtype=np.float64)
        except ValueError:
            return None
        if rgb.shape == (3,) and np.isfinite(rgb).all():
            return np.clip(rgb, 0, 255) / 255.0
    return None


def structure_inputs(fragment: Fragment, knn: int = 4, buckets: int = 16, use_color: bool = True
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The S inputs of a fragment.

    Returns:
        s_index: int64 (Ns,) positions in ``fragment.nodes`` of the nodes with a box.
        features: float32 (Ns, node_feature_dim) node features, rows in ``s_index`` order.
        edge_index: int64 (2, E) edges between rows of ``features``, both directions.
        edge_attr: float32 (E, edge_feature_dim) per-edge features.
    """
    nodes = fragment.nodes
    s_index = np.array([i for i, n in enumerate(nodes) if n.box is not None], dtype=np.int64)
    ns = len(s_index)
    fdim, edim = node_feature_dim(knn, buckets), edge_feature_dim(buckets)
    if ns == 0:
        return s_index, np.zeros((0, fdim), np.float32), np.zeros((2, 0), np.int64), np.zeros((0, edim), np.float32)
    row_of = {nodes[i].id: r for r, i in enumerate(s_index)}
    centers = np.stack([nodes[i].box.center for i in s_index])  # (Ns, 3)
    sizes = np.stack([nodes[i].box.size for i in s_index])  # (Ns, 3)
    horiz = np.sort(sizes[:, :2], axis=1)[:, ::-1]  # (Ns, 2) long side first: yaw-invariant
    height = sizes[:, 2]
    bottom = centers[:, 2] - height / 2
    floor = bottom.min()
    feats = np.zeros((ns, fdim), dtype=np.float64)
    ext = np.concatenate([horiz, height[:, None]], axis=1)
    feats[:, 0:3] = np.log(np.maximum(ext, 1e-3))
    feats[:, 3:6] = np.minimum(ext, _FAR)
    feats[:, 6] = np.clip(bottom - floor, 0, _FAR)
    feats[:, 7] = np.clip(centers[:, 2] - floor, 0, _FAR)
    feats[:, 8] = np.clip(bottom + height - floor, 0, _FAR)
    # k nearest boxes: distance, horizontal distance, relative height (sorted by distance)
    o = 9
    diff = centers[None, :, :] - centers[:, None, :]  # (Ns, Ns, 3) other minus self
    dist = np.linalg.norm(diff, axis=2)
    np.fill_diagonal(dist, np.inf)
    order = np.argsort(dist, axis=1, kind="stable")[:, :knn]
    for j in range(knn):
        if j < ns - 1:
            nb = order[:, j]
            rows = np.arange(ns)
            feats[:, o + 3 * j] = np.minimum(dist[rows, nb], _FAR)
            feats[:, o + 3 * j + 1] = np.minimum(np.linalg.norm(diff[rows, nb, :2], axis=1), _FAR)
            feats[:, o + 3 * j + 2] = np.clip(diff[rows, nb, 2], -_FAR, _FAR)
        else:
            feats[:, o + 3 * j] = _FAR
            feats[:, o + 3 * j + 1] = _FAR
    o += 3 * knn
    # edges: neighbour statistics, relation counts, GAT edge list (vectorised over the edges; every
    # sum adds the same terms in the same order as a loop over the edges would, and the norms use
    # the dot kernel of np.linalg.norm on a vector, np.vecdot, so the features are the same bits)
    n_e = len(fragment.edges)
    a = np.fromiter((row_of.get(e.source, -1) for e in fragment.edges), dtype=np.int64, count=n_e)
    b = np.fromiter((row_of.get(e.target, -1) for e in fragment.edges), dtype=np.int64, count=n_e)
    bucket = np.fromiter((relation_bucket(e.relation, buckets) for e in fragment.edges), dtype=np.int64, count=n_e)
    rel_out, rel_in = np.zeros((ns, buckets)), np.zeros((ns, buckets))
    np.add.at(rel_out, (a[a >= 0], bucket[a >= 0]), 1.0)
    np.add.at(rel_in, (b[b >= 0], bucket[b >= 0]), 1.0)
    deg_out = np.bincount(a[a >= 0], minlength=ns).astype(np.float64)
    deg_in = np.bincount(b[b >= 0], minlength=ns).astype(np.float64)
    both = (a >= 0) & (b >= 0)
    a, b, bucket = a[both], b[both], bucket[both]
    d = centers[b] - centers[a]  # (E', 3)
    h = np.minimum(np.sqrt(np.vecdot(np.ascontiguousarray(d[:, :2]), np.ascontiguousarray(d[:, :2]))), _FAR)
    dz = np.clip(d[:, 2], -_FAR, _FAR)
    d3 = np.minimum(np.sqrt(np.vecdot(d, d)), _FAR)
    # each edge in both directions, a -> b then b -> a
    u = np.stack([a, b], axis=1).reshape(-1)
    v = np.stack([b, a], axis=1).reshape(-1)
    signed = np.stack([dz, -dz], axis=1).reshape(-1)
    hh, dd = np.repeat(h, 2), np.repeat(d3, 2)
    edge_attr = np.zeros((len(u), edim))
    edge_attr[np.arange(len(u)), np.repeat(bucket, 2)] = 1.0
    edge_attr[:, buckets] = np.tile([1.0, 0.0], len(a))
    edge_attr[:, buckets + 1], edge_attr[:, buckets + 2], edge_attr[:, buckets + 3] = hh, signed, dd
    sum_h, sum_dz, sum_adz, cnt = np.zeros(ns), np.zeros(ns), np.zeros(ns), np.zeros(ns)
    np.add.at(sum_h, u, hh)
    np.add.at(sum_dz, u, signed)
    np.add.at(sum_adz, u, np.abs(signed))
    np.add.at(cnt, u, 1.0)
    safe = np.maximum(cnt, 1)
    feats[:, o:o + 5] = np.stack([np.log1p(deg_out), np.log1p(deg_in), sum_h / safe, sum_dz / safe, sum_adz / safe], axis=1)
    o += 5
    feats[:, o:o + buckets] = np.log1p(rel_out)
    feats[:, o + buckets:o + 2 * buckets] = np.log1p(rel_in)
    o += 2 * buckets
    if use_color:
        for r, i in enumerate(s_index):
            c = _mean_color(nodes[i])
            if c is not None:
                feats[r, o:o + 3] = c
                feats[r, o + 3] = 1.0
    edge_index = np.stack([u, v]).astype(np.int64).reshape(2, -1)
    return s_index, feats.astype(np.float32), edge_index, edge_attr.astype(np.float32)


class StructureGAT(nn.Module):
    """Input MLP, two GATConv layers (residual), over a fragment's edges.

    Args:
        in_dim: node feature size; edge_dim: edge feature size.
        hidden: GAT hidden units (128); heads: attention heads, averaged.

    Shapes:
        x (Ns, in_dim), edge_index (2, E), edge_attr (E, edge_dim) -> (Ns, hidden).
    """

    def __init__(self, in_dim: int, edge_dim: int, hidden: int = 128, heads: int = 2):
        super().__init__()
        self.inp = nn.Sequential(nn.Linear(in_dim, hidden), nn.LayerNorm(hidden), nn.ReLU(), nn.Linear(hidden, hidden))
        # the self-loops (edge features: the mean of the node's incoming ones, GATConv's default) are
        # added once in forward for both layers, as each GATConv would add them itself
        self.gat1 = GATConv(hidden, hidden, heads=heads, concat=False, edge_dim=edge_dim, add_self_loops=False)
        self.gat2 = GATConv(hidden, hidden, heads=heads, concat=False, edge_dim=edge_dim, add_self_loops=False)
        self.act = nn.ELU()
        self.out_dim = hidden

    def forward(self, x: torch.Tensor, edge_index: torch.Tensor, edge_attr: torch.Tensor) -> torch.Tensor:
        if x.shape[0] == 0:
            return x.new_zeros((0, self.out_dim))
        h0 = self.inp(x)  # (Ns, H)
        # no edges: the self-loops make each layer the node's own value transform
        edge_index, edge_attr = remove_self_loops(edge_index, edge_attr)
        edge_index, edge_attr = add_self_loops(edge_index, edge_attr, fill_value="mean", num_nodes=x.shape[0])
        h1 = h0 + self.act(self.gat1(h0, edge_index, edge_attr))  # (Ns, H)
        return h1 + self.gat2(self.act(h1), edge_index, edge_attr)  # (Ns, H)
