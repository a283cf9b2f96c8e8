"""Joint embedding: softmax attention over the modalities a node has, then an MLP and L2 norm.

phi_hat_i = normalize( MLP( sum_k a_ik phi_i^k ) ),  a_ik = softmax over {k : node i has k} of w_k.
Masking (rather than zero-filling) keeps a node with one modality in the same space as a node
with all five: its weights renormalise over what it has.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


def masked_modality_weights(w: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Softmax of ``w`` (K,) over the True entries of ``mask`` (N, K); rows without any are 0."""
    logits = w[None, :].expand(mask.shape[0], -1).masked_fill(~mask, float("-inf"))  # (N, K)
    a = torch.softmax(logits, dim=1)
    return torch.nan_to_num(a, nan=0.0)


class MaskedAttentionFusion(nn.Module):
    """Args: n_modalities K; dim D; hidden MLP width.

    Shapes:
        phis (N, K, D) unit rows (rows of missing modalities are ignored), mask (N, K) bool
        -> (N, D) unit rows, and the weights (N, K).
    """

    def __init__(self, n_modalities: int, dim: int = 512, hidden: int = 512):
        super().__init__()
        self.w = nn.Parameter(torch.zeros(n_modalities))
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.LayerNorm(hidden), nn.ReLU(), nn.Linear(hidden, dim))

    def forward(self, phis: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        a = masked_modality_weights(self.w, mask)  # (N, K)
        z = (a.unsqueeze(-1) * phis).sum(dim=1)  # (N, D)
        return F.normalize(z + self.mlp(z), dim=-1), a
