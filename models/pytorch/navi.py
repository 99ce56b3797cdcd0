"""E_navi: the navigation command embedding (paper Sec. 3.1)."""

from __future__ import annotations

import torch
from torch import nn

from vadv2.contract.config import VADv2Config


class NaviEncoder(nn.Module):
    """Navigation command as a one-hot (B, C) float vector -> (B, D).

    A one-hot input (rather than an index) keeps the exported graph free of gathers and lets a
    caller pass a soft command; `navi_one_hot` builds it from indices."""

    def __init__(self, config: VADv2Config):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(len(config.navi_classes), config.d_model),
            nn.ReLU(),
            nn.Linear(config.d_model, config.d_model),
        )

    def forward(self, navi: torch.Tensor) -> torch.Tensor:
        return self.mlp(navi)


def navi_one_hot(index: torch.Tensor, num_classes: int) -> torch.Tensor:
    """(B,) int64 -> (B, C) float32."""
    return nn.functional.one_hot(index, num_classes).float()
