"""The SGAligner baseline (Sarkar et al., ICCV 2023) on our inputs, as the side-by-side anchor.

Its four modalities: P (PointNet on the object's points, centred and scaled but NOT yaw
canonicalised), S (a two-layer GAT over the relationship edges whose node features are the box
centre relative to the fragment's mean: the paper's frame-dependent design), R (relation-type
count vector per object, out and in, each relation counted at its own type) and A (hashed
attribute-word counts; our attributes are the caption's words). Joint embedding: the
concatenation of the unimodal embeddings, each scaled by softmax(w)_k, L2-normalised. Losses:
the same ICL + IAL + uncertainty weighting as SGAligner++.

Fixed here rather than reproduced (method.md): PointNet normalisation outputs are used; IAL takes
log-probabilities; relation counts are aligned per relation; each fragment is centred on its own
mean, never on a mean shared with the other sub-scan.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F
from torch_geometric.nn import GATConv

from sgalign_server.model.config import ModelConfig
from sgalign_server.model.features import ATTRIBUTE_BUCKETS, FragmentTensors
from sgalign_server.model.heads import ProjectionHead
from sgalign_server.model.point_encoder import PointNet

BASELINE_MODALITIES: tuple[str, ...] = ("P", "S", "R", "A")


class SGAlignerBaseline(nn.Module):
    """Shapes: FragmentTensors of N nodes -> {"phis": (N, 4, D/4), "mask": (N, 4), "joint": (N, D)}.

    The optional mask is the (N, 5) P, M, S, T, R mask of SGAligner++; P keeps P, S keeps S and R
    (edges are structure), A follows T."""

    modalities = BASELINE_MODALITIES

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.unit = cfg.dim // len(BASELINE_MODALITIES)
        h, u = cfg.head_hidden, self.unit
        self.point = PointNet(cfg.point_widths, yaw_turns=cfg.point_yaw_turns)
        self.gat_in = nn.Linear(3, cfg.gat_hidden)
        self.gat1 = GATConv(cfg.gat_hidden, cfg.gat_hidden, heads=cfg.gat_heads, concat=False)
        self.gat2 = GATConv(cfg.gat_hidden, cfg.gat_hidden, heads=cfg.gat_heads, concat=False)
        self.heads = nn.ModuleDict({
            "P": ProjectionHead(self.point.out_dim, h, u),
            "S": ProjectionHead(cfg.gat_hidden, h, u),
            "R": ProjectionHead(2 * cfg.relation_buckets, h, u),
            "A": ProjectionHead(ATTRIBUTE_BUCKETS, h, u),
        })
        self.w = nn.Parameter(torch.zeros(len(BASELINE_MODALITIES)))

    def forward(self, ft: FragmentTensors, mask: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        m5 = ft.mask if mask is None else (mask & ft.mask)
        n = ft.n
        has_p = m5[:, 0]
        has_s = m5[:, 2]
        has_r = has_s & (ft.rel_count.sum(1) > 0)
        has_a = m5[:, 3] & (ft.attr_count.sum(1) > 0)
        bmask = torch.stack([has_p, has_s, has_r, has_a], dim=1)  # (N, 4)
        phis = torch.zeros((n, 4, self.unit))
        if n and has_p.any():
            # its config sets yaw_canonical=False: the points keep the fragment's orientation
            phis[ft.p_index, 0] = self.heads["P"](self.point(ft.p_points, ft.p_logr))
        if n and has_s.any():
            x = F.relu(self.gat_in(ft.s_centroid))
            ei = ft.edge_index
            x = F.elu(self.gat1(x, ei))
            x = self.gat2(x, ei)
            phis[ft.s_index, 1] = self.heads["S"](x)
        if n and has_r.any():
            phis[:, 2] = self.heads["R"](torch.log1p(ft.rel_count))
        if n and has_a.any():
            phis[:, 3] = self.heads["A"](torch.log1p(ft.attr_count))
        phis = phis * bmask.unsqueeze(-1)
        a = torch.softmax(self.w, dim=0)  # (4,)
        joint = F.normalize((phis * a[None, :, None]).reshape(n, -1), dim=-1)  # (N, D)
        return {"phis": phis, "mask": bmask, "joint": joint}
