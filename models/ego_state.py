"""E_state: the ego-state embedding (paper Sec. 3.1)."""

from __future__ import annotations

import torch
from torch import nn

from .config import VADv2Config


class EgoStateEncoder(nn.Module):
    """Ego state (B, E) in the order of `config.ego_state_fields` (SI units) -> (B, D)."""

    def __init__(self, config: VADv2Config):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(len(config.ego_state_fields), config.d_model),
            nn.ReLU(),
            nn.Linear(config.d_model, config.d_model),
        )

    def forward(self, ego_state: torch.Tensor) -> torch.Tensor:
        return self.mlp(ego_state)
