"""Projection heads: each unimodal feature into the common D-dimensional space."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


class ProjectionHead(nn.Module):
    """3-layer MLP with LayerNorm + ReLU, output L2-normalised.

    Args:
        in_dim: input feature size; hidden: hidden width; dim: output size D; dropout: between layers.

    Shapes:
        (B, in_dim) -> (B, dim), unit rows.
    """

    def __init__(self, in_dim: int, hidden: int = 256, dim: int = 512, dropout: float = 0.0):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(in_dim, hidden), nn.LayerNorm(hidden), nn.ReLU(), nn.Dropout(dropout),
            nn.Linear(hidden, hidden), nn.LayerNorm(hidden), nn.ReLU(), nn.Dropout(dropout),
            nn.Linear(hidden, dim),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.net(x), dim=-1)
