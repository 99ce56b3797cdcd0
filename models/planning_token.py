"""Planning tokens (paper Eq. 2): each vocabulary trajectory becomes a D-dimensional embedding."""

from __future__ import annotations

import math

import torch
from torch import nn

from .config import VADv2Config


def sinusoidal_encoding(trajectories: torch.Tensor, num_frequencies: int) -> torch.Tensor:
    """Eq. 2, applied to every coordinate of every waypoint.

    trajectories: (..., T, 2) in metres. Returns (..., T * 2 * 2L) laid out as
    [waypoint i][coordinate x, y][frequency j][cos, sin], with
    gamma(pos, j) = (cos(pos / 10000^(2*pi*j/L)), sin(pos / 10000^(2*pi*j/L))).
    """
    j = torch.arange(num_frequencies, dtype=trajectories.dtype, device=trajectories.device)
    inv_freq = torch.exp(-(2.0 * math.pi * j / num_frequencies) * math.log(10000.0))  # (L,)
    angles = trajectories.unsqueeze(-1) * inv_freq  # (..., T, 2, L)
    encoded = torch.stack((torch.cos(angles), torch.sin(angles)), dim=-1)  # (..., T, 2, L, 2)
    return encoded.flatten(-4)  # (..., T*2*L*2)


class PlanningTokenEncoder(nn.Module):
    """E(a): Eq. 2's encoding followed by an MLP to d_model."""

    def __init__(self, config: VADv2Config):
        super().__init__()
        self.num_frequencies = config.num_frequencies
        in_dim = config.num_waypoints * 2 * 2 * config.num_frequencies
        self.mlp = nn.Sequential(
            nn.Linear(in_dim, config.d_model),
            nn.ReLU(),
            nn.Linear(config.d_model, config.d_model),
        )

    def forward(self, trajectories: torch.Tensor) -> torch.Tensor:
        """(..., T, 2) metres -> (..., D)."""
        return self.mlp(sinusoidal_encoding(trajectories, self.num_frequencies))
