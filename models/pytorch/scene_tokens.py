"""Scene tokens (paper Sec. 3.1): grouped embeddings the planner attends to.

A scene is a mapping group name -> (tokens, mask): tokens (B, M_g, D) float32, mask (B, M_g) bool
with True for a real token and False for padding. M_g may differ per group and per call.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class SceneTokens:
    tokens: dict[str, torch.Tensor]  # name -> (B, M_g, D)
    masks: dict[str, torch.Tensor]  # name -> (B, M_g) bool, True = valid

    def __post_init__(self) -> None:
        if set(self.tokens) != set(self.masks):
            raise ValueError(
                f"tokens and masks name different groups: {sorted(self.tokens)} vs {sorted(self.masks)}"
            )
        for name, t in self.tokens.items():
            m = self.masks[name]
            if t.ndim != 3 or m.shape != t.shape[:2]:
                raise ValueError(
                    f"group {name!r}: tokens must be (B, M, D) and mask (B, M), got {tuple(t.shape)}, {tuple(m.shape)}"
                )

    @property
    def batch_size(self) -> int:
        return next(iter(self.tokens.values())).shape[0]

    def pad(self, name: str, extra: int, value: float = 0.0) -> SceneTokens:
        """A copy with `extra` padding tokens appended to one group (used to test mask invariance)."""
        t, m = self.tokens[name], self.masks[name]
        pad_t = torch.full((t.shape[0], extra, t.shape[2]), value, dtype=t.dtype)
        pad_m = torch.zeros((m.shape[0], extra), dtype=torch.bool)
        return SceneTokens(
            {**self.tokens, name: torch.cat([t, pad_t], 1)},
            {**self.masks, name: torch.cat([m, pad_m], 1)},
        )
