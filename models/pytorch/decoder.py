"""The cascaded Transformer decoder phi of Eq. 3.

Planning tokens are the queries; each scene-token group in turn is the key/value of one stage
(cross-attention + FFN, each with a residual and post-norm). There is no self-attention across the
vocabulary, so cost is linear in the number of queries N, and every query is scored independently:
a trajectory's logit does not depend on which other trajectories are in the batch.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from vadv2.contract.config import VADv2Config

from .scene_tokens import SceneTokens


class CrossAttention(nn.Module):
    """Multi-head attention from queries to one group's tokens, with a learned always-valid null
    key/value so a fully padded (or empty) group yields a defined output instead of NaN."""

    def __init__(self, config: VADv2Config):
        super().__init__()
        d = config.d_model
        self.num_heads = config.num_heads
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d, 2 * d)
        self.out = nn.Linear(d, d)
        self.null_kv = nn.Parameter(torch.zeros(1, 1, d))

    def forward(self, x: torch.Tensor, tokens: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """x (B, N, D) queries, or (N, D) shared by the whole batch; tokens (B, M, D); mask (B, M)
        True = valid. Returns (B, N, D). Dynamic: B, N, M.

        Shared queries are projected once, not once per batch element: for the vocabulary this
        makes the first stage's query projection a function of constants only, which export folds."""
        b, d = tokens.shape[0], tokens.shape[2]
        n = x.shape[-2]
        h, dh = self.num_heads, d // self.num_heads
        tokens = torch.cat([self.null_kv.expand(b, 1, d), tokens], dim=1)  # (B, 1+M, D)
        valid = torch.cat([mask.new_ones((b, 1)), mask], dim=1)  # (B, 1+M); also for M = 0
        q = self.q(x).view(*x.shape[:-2], n, h, dh).transpose(-2, -3)  # (B, H, N, dh) or (H, N, dh)
        k, v = self.kv(tokens).view(b, -1, 2, h, dh).permute(2, 0, 3, 1, 4)  # 2 x (B, H, 1+M, dh)
        # Padding as an additive bias of 0 / -inf built on the small (B, 1+M) mask: exactly a masked
        # fill (x + 0 == x, x - inf == -inf), but the exported graph then adds over the large
        # (B, H, N, 1+M) scores instead of a Where that also reads a broadcast condition there.
        bias = torch.zeros_like(valid, dtype=q.dtype).masked_fill(~valid, float("-inf"))  # (B, 1+M)
        scores = q @ k.transpose(-1, -2) / math.sqrt(dh) + bias[:, None, None, :]  # (B, H, N, 1+M)
        attn = scores.softmax(dim=-1) @ v  # (B, H, N, dh)
        return self.out(attn.transpose(1, 2).reshape(b, n, d))  # (B, N, D)


class DecoderStage(nn.Module):
    def __init__(self, config: VADv2Config):
        super().__init__()
        d = config.d_model
        self.attn = CrossAttention(config)
        self.norm1 = nn.LayerNorm(d)
        self.ffn = nn.Sequential(nn.Linear(d, config.ffn_dim), nn.ReLU(), nn.Linear(config.ffn_dim, d))
        self.norm2 = nn.LayerNorm(d)
        self.dropout = nn.Dropout(config.dropout)

    def forward(self, x: torch.Tensor, tokens: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        x = self.norm1(x + self.dropout(self.attn(x, tokens, mask)))
        return self.norm2(x + self.dropout(self.ffn(x)))


class CascadedPlanningDecoder(nn.Module):
    """phi(E(a), E_scene): num_decoder_layers x (one stage per non-empty scene group)."""

    def __init__(self, config: VADv2Config):
        super().__init__()
        self.group_order = [g.name for g in config.active_groups]
        self.stages = nn.ModuleList(
            DecoderStage(config) for _ in range(config.num_decoder_layers) for _ in self.group_order
        )

    def forward(self, queries: torch.Tensor, scene: SceneTokens) -> torch.Tensor:
        """queries (B, N, D), or (N, D) shared by the batch -> (B, N, D)."""
        x = queries
        for i, stage in enumerate(self.stages):
            name = self.group_order[i % len(self.group_order)]
            x = stage(x, scene.tokens[name], scene.masks[name])
        return x
