"""Planning tokens (paper Eq. 2): each vocabulary trajectory becomes a D-dimensional embedding."""

from __future__ import annotations

import math

import torch
from torch import nn

from vadv2.contract.config import VADv2Config


def sinusoidal_encoding(
    trajectories: torch.Tensor, num_frequencies: int, encoding: str = "paper"
) -> torch.Tensor:
    """Eq. 2, applied to every coordinate of every waypoint.

    trajectories: (..., T, 2) in metres. Returns (..., T * 2 * 2L) laid out as
    [waypoint i][coordinate x, y][frequency j][cos, sin], with
        "paper": gamma(pos, j) = (cos(pos / 10000^(2*pi*j/L)), sin(pos / 10000^(2*pi*j/L))), Eq. 2 as
                 printed: the frequencies fall so fast that only the first ~L/12 vary over +-100 m;
        "vad":   the angle is pos * 2*pi / 10000^(j/L), as the official VAD code (pos2posemb) has it:
                 wavelengths from 1 m to 10 km, so nearly every channel varies over the vocabulary.
    """
    j = torch.arange(num_frequencies, dtype=trajectories.dtype, device=trajectories.device)
    if encoding == "paper":
        inv_freq = torch.exp(-(2.0 * math.pi * j / num_frequencies) * math.log(10000.0))  # (L,)
    elif encoding == "vad":
        inv_freq = 2.0 * math.pi * torch.exp(-(j / num_frequencies) * math.log(10000.0))  # (L,)
    else:
        raise ValueError(f"unknown planning-token encoding {encoding!r}")
    angles = trajectories.unsqueeze(-1) * inv_freq  # (..., T, 2, L)
    encoded = torch.stack((torch.cos(angles), torch.sin(angles)), dim=-1)  # (..., T, 2, L, 2)
    return encoded.flatten(-4)  # (..., T*2*L*2)


class PlanningTokenEncoder(nn.Module):
    """E(a): Eq. 2's encoding, standardised per channel over the vocabulary, then an MLP to D.

    Why standardise: with the exponent 2*pi*j/L most of Eq. 2's channels barely vary over a
    vocabulary spanning ~100 m (cos ~ 1, sin ~ 0), so raw encodings of all trajectories are nearly
    identical and the MLP sees their differences as a tiny perturbation; training then crawls
    (measured: full-vocabulary cross-entropy stuck near uniform). Centring and scaling each channel
    by its spread over the vocabulary (a fixed buffer, so candidates get the same transform)
    keeps Eq. 2 and makes the differences the signal."""

    def __init__(self, config: VADv2Config, vocabulary: torch.Tensor | None = None):
        super().__init__()
        self.num_frequencies = config.num_frequencies
        self.encoding = config.token_encoding
        in_dim = config.num_waypoints * 2 * 2 * config.num_frequencies
        mean, std = torch.zeros(in_dim), torch.ones(in_dim)
        if vocabulary is not None:
            enc = sinusoidal_encoding(
                vocabulary.float(), config.num_frequencies, self.encoding
            )  # (N, in_dim)
            # Channels constant over the vocabulary are zeroed rather than blown up.
            mean, std = enc.mean(0), enc.std(0).clamp(min=1e-2)
        self.register_buffer("enc_mean", mean)
        self.register_buffer("enc_std", std)
        self.mlp = nn.Sequential(
            nn.Linear(in_dim, config.d_model),
            nn.ReLU(),
            nn.Linear(config.d_model, config.d_model),
        )

    def forward(self, trajectories: torch.Tensor) -> torch.Tensor:
        """(..., T, 2) metres -> (..., D)."""
        enc = sinusoidal_encoding(trajectories, self.num_frequencies, self.encoding)
        return self.mlp((enc - self.enc_mean) / self.enc_std)
