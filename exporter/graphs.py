"""The two exported graphs and their input/output specifications.

planner.onnx scores the whole vocabulary from scene tokens. The vocabulary's planning-token
embeddings E(a) (Eq. 2 + MLP) are computed here once and stored as a constant, and because the
decoder projects shared queries once (not per batch element) the first stage's query projection
of E(a) is a function of constants that the exporter folds: the graph evaluates no sinusoidal
encoding and no planning-token MLP for the vocabulary at run time. Extra candidate trajectories
(B, K, T, 2), K >= 0, are encoded at run time and scored by the same decoder; since trajectories
are scored independently (no self-attention across queries) this equals scoring them inside the
vocabulary. One softmax spans vocabulary and candidates, so their probabilities are comparable.

encoder.onnx maps the sensor images to scene tokens and the scene-token heads' predictions.
"""

from __future__ import annotations

import torch
from torch import nn

from vadv2.models.model import VADv2
from vadv2.models.scene_tokens import SceneTokens

# Shapes use symbolic names for dynamic dimensions: B batch, M_<group> tokens, K candidates.
UNITS = {
    "navi": "one-hot over navi_classes",
    "ego_state": "SI units in ego_state_fields order (m/s, m/s^2, rad/s, rad), ego frame x forward y left",
    "candidates": "metres, ego frame x forward y left, waypoint t at (t+1)*dt s",
    "images": "grayscale 0-255, oldest frame first, x forward = columns, y left = up",
}


def planner_inputs(model: VADv2) -> list[dict]:
    c = model.config
    specs = []
    for g in c.active_groups:
        specs.append(
            {
                "name": f"{g.name}_tokens",
                "shape": ["B", f"M_{g.name}", c.d_model],
                "dtype": "float32",
                "default_size": g.size,
            }
        )
        specs.append(
            {
                "name": f"{g.name}_mask",
                "shape": ["B", f"M_{g.name}"],
                "dtype": "bool",
                "units": "True = real token, False = padding",
            }
        )
    specs.append(
        {"name": "navi", "shape": ["B", len(c.navi_classes)], "dtype": "float32", "units": UNITS["navi"]}
    )
    specs.append(
        {
            "name": "ego_state",
            "shape": ["B", len(c.ego_state_fields)],
            "dtype": "float32",
            "units": UNITS["ego_state"],
        }
    )
    specs.append(
        {
            "name": "candidates",
            "shape": ["B", "K", c.num_waypoints, 2],
            "dtype": "float32",
            "units": UNITS["candidates"],
        }
    )
    return specs


def planner_outputs(model: VADv2) -> list[dict]:
    n = model.config.vocab_size
    return [
        {
            "name": "logits",
            "shape": ["B", n],
            "dtype": "float32",
            "units": "unnormalised score per vocabulary entry",
        },
        {
            "name": "probabilities",
            "shape": ["B", n],
            "dtype": "float32",
            "units": "softmax over vocabulary and candidates together",
        },
        {"name": "candidate_logits", "shape": ["B", "K"], "dtype": "float32", "units": "score per candidate"},
        {
            "name": "candidate_probabilities",
            "shape": ["B", "K"],
            "dtype": "float32",
            "units": "same softmax as probabilities",
        },
    ]


ENCODER_PREDICTIONS = {
    "agent_logits": (["B", "M_agent"], "existence logit per agent token"),
    "agent_boxes": (["B", "M_agent", 6], "x, y (m), length, width (m), cos, sin of heading; ego frame"),
    "agent_velocity": (["B", "M_agent", 2], "m/s, ego frame"),
    "agent_motion": (["B", "M_agent", "modes", "T", 2], "future positions relative to the agent, m"),
    "agent_mode_logits": (["B", "M_agent", "modes"], "logit per motion mode"),
    "map_logits": (["B", "M_map", "map_classes"], "logit per map class (map_classes order)"),
    "map_points": (["B", "M_map", "P", 2], "polyline points, m, ego frame"),
}


def encoder_inputs(model: VADv2) -> list[dict]:
    c = model.config
    return [
        {
            "name": "images",
            "shape": ["B", c.image_history, c.image_height, c.image_width],
            "dtype": "uint8",
            "units": UNITS["images"],
        }
    ]


def encoder_outputs(model: VADv2) -> list[dict]:
    specs = []
    for g in model.config.active_groups:
        specs.append(
            {"name": f"{g.name}_tokens", "shape": ["B", g.size, model.config.d_model], "dtype": "float32"}
        )
        specs.append({"name": f"{g.name}_mask", "shape": ["B", g.size], "dtype": "bool"})
    specs += [
        {"name": k, "shape": s, "dtype": "float32", "units": u} for k, (s, u) in ENCODER_PREDICTIONS.items()
    ]
    return specs


def _unpack(groups: list[str], inputs: tuple[torch.Tensor, ...]) -> tuple:
    """planner.onnx's positional inputs -> (scene tokens, navi, ego_state, candidates)."""
    g = len(groups)
    tokens = dict(zip(groups, inputs[0 : 2 * g : 2], strict=True))
    masks = dict(zip(groups, inputs[1 : 2 * g : 2], strict=True))
    navi, ego_state, candidates = inputs[2 * g :]
    return SceneTokens(tokens, masks), navi, ego_state, candidates


def _padded_candidate_tokens(planner, candidates: torch.Tensor) -> torch.Tensor:
    """Planning tokens of the candidates (B, K, T, 2) and of one appended dummy: (B, K+1, D).
    Callers drop the dummy's score. onnxruntime rewrites the encoding's Reshape to infer a size
    (0, 0, -1), which fails on an empty (K = 0) tensor, and callers mostly send none."""
    dummy = candidates.new_zeros((candidates.shape[0], 1, *candidates.shape[2:]))  # (B, 1, T, 2)
    return planner.planning_token(torch.cat([candidates, dummy], dim=1))  # (B, K+1, D)


def _outputs(logits: torch.Tensor, cand_logits: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """planner.onnx's outputs: one softmax over vocabulary (B, N) and candidates (B, K) together."""
    probs = torch.cat([logits, cand_logits], dim=-1).softmax(-1)  # (B, N + K)
    n = logits.shape[1]
    return logits, probs[:, :n], cand_logits, probs[:, n:]


class PlannerGraph(nn.Module):
    def __init__(self, model: VADv2):
        super().__init__()
        if model.config.planner != "probabilistic":
            raise ValueError(
                "only the probabilistic planner is exported for serving; the deterministic baseline is evaluated in PyTorch"
            )
        self.planner = model.planner
        self.groups = [g.name for g in model.config.active_groups]
        with torch.no_grad():
            self.register_buffer(
                "vocab_tokens", self.planner.planning_token(self.planner.vocabulary)
            )  # (N, D), folded

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        scene, navi, ego_state, candidates = _unpack(self.groups, inputs)
        logits = self.planner.score_tokens(self.vocab_tokens, scene, navi, ego_state)  # (B, N)
        padded = _padded_candidate_tokens(self.planner, candidates)  # (B, K+1, D)
        cand_logits = self.planner.score_tokens(padded, scene, navi, ego_state)[:, :-1]  # (B, K)
        return _outputs(logits, cand_logits)


# Entries the int8_rerank planner rescores in fp32: on the shipped model's 256 validation scenes
# the fp32 top-1 was always among the quantised pass's top 64 (64 queries: 1.6 % of the vocabulary's).
RERANK_K = 64


class RerankPlannerGraph(nn.Module):
    """planner.onnx's inputs and outputs, computed in two passes: the whole vocabulary is scored,
    its `k` best entries and the candidates are scored again by a second copy of the planner, and
    those logits replace the first pass's (one softmax spans everything, as in planner.onnx).
    The exporter quantises only the first pass (`quantize.quantize_first_pass`), so the trajectories that
    decide the answer and the switching probability carry fp32 scores, and the cheap int8 pass
    only chooses which ones those are; its errors in the tail move the normaliser a little."""

    def __init__(self, model: VADv2, k: int = RERANK_K):
        super().__init__()
        self.first = PlannerGraph(model)
        # The same module scores both passes; quantize_first_pass tells them apart by graph position.
        self.exact = self.first.planner
        self.k = min(k, model.config.vocab_size)
        self.groups = self.first.groups

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        scene, navi, ego_state, candidates = _unpack(self.groups, inputs)
        first = self.first.planner.score_tokens(self.first.vocab_tokens, scene, navi, ego_state)  # (B, N)
        top = first.topk(self.k, dim=-1).indices  # (B, k)
        # The k entries' planning tokens are gathered from the precomputed ones: encoding them again
        # costs onnxruntime's scalar Sin/Cos ~2 ms (measured), and only the candidates need it.
        tokens = torch.cat(
            [self.first.vocab_tokens[top], _padded_candidate_tokens(self.exact, candidates)], dim=1
        )  # (B, k + K + 1, D)
        exact = self.exact.score_tokens(tokens, scene, navi, ego_state)[:, :-1]  # (B, k + K)
        logits = first.scatter(1, top, exact[:, : self.k])  # (B, N): the k entries' fp32 logits
        cand_logits = exact[:, self.k :]  # (B, K)
        return _outputs(logits, cand_logits)


class EncoderGraph(nn.Module):
    def __init__(self, model: VADv2):
        super().__init__()
        self.encoder = model.scene_encoder
        self.groups = [g.name for g in model.config.active_groups]

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, ...]:
        scene, pred = self.encoder(images)
        out = []
        for name in self.groups:
            out += [scene.tokens[name], scene.masks[name]]
        return (*out, *(pred[k] for k in ENCODER_PREDICTIONS))
