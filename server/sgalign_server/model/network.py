"""SGAligner++: five unimodal encoders + projection heads + masked attention fusion.

Read bottom-up: point_encoder, structure_encoder, text_encoder -> heads -> fusion -> here.
"""

from __future__ import annotations

import torch
from torch import nn

from sgalign_server.model.config import MODALITY_ORDER, ModelConfig
from sgalign_server.model.features import FragmentTensors
from sgalign_server.model.fusion import MaskedAttentionFusion
from sgalign_server.model.heads import ProjectionHead
from sgalign_server.model.point_encoder import CONTEXT_DIM, PointNet
from sgalign_server.model.structure_encoder import StructureGAT, edge_feature_dim, node_feature_dim


class SGAlignerPP(nn.Module):
    """Shapes: FragmentTensors of N nodes (+ optional bool (N, 5) mask narrowing what is used)
    -> {"phis": (N, 5, D) unit rows (zero where absent), "mask": (N, 5), "joint": (N, D) unit rows,
    "weights": (N, 5)}. Nodes left with no modality get a zero joint row."""

    modalities: tuple[str, ...] = MODALITY_ORDER

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d, h = cfg.dim, cfg.head_hidden
        self.point_p = PointNet(cfg.point_widths, yaw_turns=cfg.point_yaw_turns)
        self.point_m = PointNet(cfg.point_widths, yaw_turns=cfg.point_yaw_turns)
        self.structure = StructureGAT(node_feature_dim(cfg.knn, cfg.relation_buckets), edge_feature_dim(cfg.relation_buckets),
                                      cfg.gat_hidden, cfg.gat_heads)
        ctx = CONTEXT_DIM if cfg.point_context else 0  # context features follow the PointNet's
        self.heads = nn.ModuleDict({
            "P": ProjectionHead(self.point_p.out_dim + ctx, h, d, cfg.dropout),
            "M": ProjectionHead(self.point_m.out_dim + ctx, h, d, cfg.dropout),
            "S": ProjectionHead(self.structure.out_dim, h, d, cfg.dropout),
            "T": ProjectionHead(cfg.text_dim, h, d, cfg.dropout),
            "R": ProjectionHead(cfg.text_dim, h, d, cfg.dropout),
        })
        self.fusion = MaskedAttentionFusion(len(MODALITY_ORDER), d, cfg.fusion_hidden)

    def mesh_features(self, ft: FragmentTensors) -> torch.Tensor:
        """(Nm, W + 1) the M PointNet's pooled features: those a mesh cache supplied
        (``ft.m_pooled``) and the PointNet's for the rest (rows ``ft.m_todo``, inputs ``m_points``)."""
        if ft.m_pooled is None:
            return self.point_m(ft.m_points, ft.m_logr)
        if ft.m_todo is None or ft.m_todo.numel() == 0:
            return ft.m_pooled
        return ft.m_pooled.index_put((ft.m_todo,), self.point_m(ft.m_points, ft.m_logr))

    def _with_context(self, pooled: torch.Tensor, ctx: torch.Tensor | None) -> torch.Tensor:
        """(B, W + 1 [+ CONTEXT_DIM]): the PointNet's features, then the context ones when configured."""
        if not self.cfg.point_context:
            return pooled
        if ctx is None:
            raise ValueError("point_context: the fragment tensors carry no context features (featurize with this config)")
        return torch.cat([pooled, ctx.to(pooled.dtype)], dim=1)

    def unimodal(self, ft: FragmentTensors, mask: torch.Tensor) -> torch.Tensor:
        """(N, 5, D): each modality's embedding, computed only where ``mask`` has it."""
        phis = ft.mask.new_zeros((ft.n, len(MODALITY_ORDER), self.cfg.dim), dtype=torch.float32)
        if ft.n == 0:
            return phis
        wanted = [m in self.cfg.modalities for m in MODALITY_ORDER]
        if wanted[0] and mask[:, 0].any():
            phis[ft.p_index, 0] = self.heads["P"](self._with_context(self.point_p(ft.p_points, ft.p_logr), ft.p_ctx))
        if wanted[1] and mask[:, 1].any():
            phis[ft.m_index, 1] = self.heads["M"](self._with_context(self.mesh_features(ft), ft.m_ctx))
        if wanted[2] and mask[:, 2].any():
            phis[ft.s_index, 2] = self.heads["S"](self.structure(ft.s_feat, ft.edge_index, ft.edge_attr))
        if wanted[3] and mask[:, 3].any():
            phis[ft.t_index, 3] = self.heads["T"](ft.t_emb)
        if wanted[4] and mask[:, 4].any():
            phis[ft.r_index, 4] = self.heads["R"](ft.r_emb)
        return phis

    def forward(self, ft: FragmentTensors, mask: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        mask = ft.mask if mask is None else (mask & ft.mask)
        allowed = torch.tensor([m in self.cfg.modalities for m in MODALITY_ORDER], device=mask.device)
        mask = mask & allowed[None, :]
        phis = self.unimodal(ft, mask)
        phis = phis * mask.unsqueeze(-1)
        joint, weights = self.fusion(phis, mask)
        joint = joint * mask.any(1, keepdim=True)
        return {"phis": phis, "mask": mask, "joint": joint, "weights": weights}
