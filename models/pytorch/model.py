"""VADv2: scene encoder + planner (probabilistic, Eq. 3; or the deterministic ablation).

Departure from Eq. 3: the paper writes p(a) = sigmoid(MLP(...)). We keep the MLP's logit per
trajectory but normalise with a softmax over the vocabulary, because the distribution loss (Eq. 5)
is a cross-entropy against a categorical p_data over the vocabulary, and the service's confidence
(top-1 probability) is only meaningful when the probabilities sum to one. Independent sigmoids
would make the top probability depend on how many near-duplicates the vocabulary holds.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from vadv2.contract.config import VADv2Config

from .decoder import CascadedPlanningDecoder
from .ego_state import EgoStateEncoder
from .navi import NaviEncoder
from .planning_token import PlanningTokenEncoder
from .scene_encoder import SceneEncoder
from .scene_tokens import SceneTokens


@dataclass
class HeadOutput:
    """The planning head's raw output, before ranking (the ranked answer the service returns is a
    `Plan`: the SDK's type, `PlanResponse` on the wire)."""

    # probabilistic: logits (B, N) over the scored trajectories; deterministic: None
    logits: torch.Tensor | None
    # deterministic: the regressed trajectory (B, T, 2); probabilistic: None
    trajectory: torch.Tensor | None

    def float(self) -> HeadOutput:
        """fp32 copy (losses and metrics run in fp32 after a bf16 autocast forward)."""
        return HeadOutput(*(None if t is None else t.float() for t in (self.logits, self.trajectory)))


class ProbabilisticPlanner(nn.Module):
    """logit(a) = MLP(phi(E(a), E_scene) + E_navi + E_state)  (Eq. 3, before normalisation)."""

    def __init__(self, config: VADv2Config, vocabulary: torch.Tensor):
        super().__init__()
        self.config = config
        self.register_buffer("vocabulary", vocabulary.float().clone())  # (N, T, 2)
        self.planning_token = PlanningTokenEncoder(config, self.vocabulary)
        self.decoder = CascadedPlanningDecoder(config)
        self.navi = NaviEncoder(config)
        self.ego_state = EgoStateEncoder(config)
        d = config.d_model
        self.score = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, 1))

    def score_tokens(
        self, planning_tokens: torch.Tensor, scene: SceneTokens, navi: torch.Tensor, ego_state: torch.Tensor
    ) -> torch.Tensor:
        """planning_tokens (B, N, D), or (N, D) shared by the batch -> logits (B, N)."""
        x = self.decoder(planning_tokens, scene)  # (B, N, D)
        x = x + (self.navi(navi) + self.ego_state(ego_state)).unsqueeze(1)  # (B, N, D)
        return self.score(x).squeeze(-1)  # (B, N)

    def forward(
        self,
        scene: SceneTokens,
        navi: torch.Tensor,
        ego_state: torch.Tensor,
        vocab_index: torch.Tensor | None = None,
    ) -> HeadOutput:
        """Scores the whole vocabulary, or the subset `vocab_index` (S,) during training."""
        trajectories = self.vocabulary if vocab_index is None else self.vocabulary[vocab_index]
        return HeadOutput(self.score_tokens(self.planning_token(trajectories), scene, navi, ego_state), None)


class DeterministicPlanner(nn.Module):
    """The paper's deterministic ablation: one learned query through the same decoder, then an
    MLP that regresses the T x 2 trajectory."""

    def __init__(self, config: VADv2Config, vocabulary: torch.Tensor):
        super().__init__()
        self.config = config
        # Kept so both planners carry the vocabulary they were trained beside (reports use it).
        self.register_buffer("vocabulary", vocabulary.float().clone())
        d = config.d_model
        self.query = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.decoder = CascadedPlanningDecoder(config)
        self.navi = NaviEncoder(config)
        self.ego_state = EgoStateEncoder(config)
        self.regress = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, config.num_waypoints * 2))

    def forward(
        self,
        scene: SceneTokens,
        navi: torch.Tensor,
        ego_state: torch.Tensor,
        vocab_index: torch.Tensor | None = None,
    ) -> HeadOutput:
        b = scene.batch_size
        x = self.decoder(self.query.expand(b, -1, -1), scene).squeeze(1)  # (B, D)
        x = x + self.navi(navi) + self.ego_state(ego_state)
        return HeadOutput(None, self.regress(x).view(b, self.config.num_waypoints, 2))  # (B, T, 2)


class VADv2(nn.Module):
    def __init__(self, config: VADv2Config, vocabulary: torch.Tensor):
        super().__init__()
        expected = (config.vocab_size, config.num_waypoints, 2)
        if tuple(vocabulary.shape) != expected:
            raise ValueError(f"vocabulary must have shape {expected}, got {tuple(vocabulary.shape)}")
        self.config = config
        self.scene_encoder = SceneEncoder(config)
        planner_cls = ProbabilisticPlanner if config.planner == "probabilistic" else DeterministicPlanner
        self.planner = planner_cls(config, vocabulary)

    def set_ego_normalization(self, ego_states: torch.Tensor) -> None:
        self.planner.ego_state.set_normalization(ego_states)

    @property
    def vocabulary(self) -> torch.Tensor:
        return self.planner.vocabulary

    def forward(
        self,
        images: torch.Tensor,
        navi: torch.Tensor,
        ego_state: torch.Tensor,
        vocab_index: torch.Tensor | None = None,
    ) -> tuple[HeadOutput, dict[str, torch.Tensor]]:
        """images (B, history, H, W); navi (B, C) one-hot; ego_state (B, E).
        Returns the planner output and the scene-token predictions."""
        scene, predictions = self.scene_encoder(images)
        return self.planner(scene, navi, ego_state, vocab_index), predictions

    @torch.no_grad()
    def plan(
        self, images: torch.Tensor, navi: torch.Tensor, ego_state: torch.Tensor, top_k: int = 5
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Ranked proposals: trajectories (B, K, T, 2) and their probabilities (B, K).
        The deterministic planner returns its single trajectory with probability 1."""
        out, _ = self(images, navi, ego_state)
        if out.logits is None:
            return out.trajectory.unsqueeze(1), torch.ones(out.trajectory.shape[0], 1)
        probs, idx = out.logits.softmax(-1).topk(top_k, dim=-1)
        return self.vocabulary[idx], probs
