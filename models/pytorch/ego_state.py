"""E_state: the ego-state embedding (paper Sec. 3.1)."""

from __future__ import annotations

import torch
from torch import nn

from vadv2.contract.config import VADv2Config


class EgoStateEncoder(nn.Module):
    """Ego state (B, E) in the order of `config.ego_state_fields` (SI units) -> (B, D).

    Inputs are standardised with the training data's per-field mean and std (buffers set by the
    trainer, stored in the checkpoint and the exported graph): raw speed (~20 m/s, std 2.6) would
    otherwise swamp the fields that matter as much."""

    def __init__(self, config: VADv2Config):
        super().__init__()
        n = len(config.ego_state_fields)
        self.register_buffer("mean", torch.zeros(n))
        self.register_buffer("std", torch.ones(n))
        self.mlp = nn.Sequential(
            nn.Linear(len(config.ego_state_fields), config.d_model),
            nn.ReLU(),
            nn.Linear(config.d_model, config.d_model),
        )

    @torch.no_grad()
    def set_normalization(self, samples: torch.Tensor) -> None:
        """samples (S, E): the training split's ego states."""
        self.mean.copy_(samples.mean(0))
        self.std.copy_(samples.std(0).clamp(min=1e-3))

    def forward(self, ego_state: torch.Tensor) -> torch.Tensor:
        return self.mlp((ego_state - self.mean) / self.std)
