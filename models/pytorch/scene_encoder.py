"""Scene encoder (paper Sec. 3.1): sensor images -> map, agent and image tokens.

The sensor is a stack of ego-centred top-down grayscale frames (image_history, H, W), uint8, from
the simulator's renderer: the ego sits at a fixed pixel, x forward points right, y left points up.
A small CNN stands in for the paper's BEV encoder and gives a feature map whose cells are the image
tokens; learned agent and map queries attend to it (MapTRv2 / VAD style) and are supervised by the
scene-token losses through the heads below. The traffic-element group has no encoder here:
highway-env has no traffic lights or stop signs, so it stays empty.
"""

from __future__ import annotations

import torch
from torch import nn

from vadv2.contract.config import VADv2Config

from .decoder import CrossAttention, DecoderStage
from .scene_tokens import SceneTokens

# Head outputs are in units of POS_SCALE metres, so targets of tens of metres start near 1.
POS_SCALE = 10.0


def _conv_block(c_in: int, c_out: int) -> nn.Sequential:
    # GroupNorm rather than BatchNorm: batch-size independent, identical under DDP and in export.
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=2, padding=1),
        nn.GroupNorm(8 if c_out % 8 == 0 else 1, c_out),
        nn.ReLU(),
        nn.Conv2d(c_out, c_out, 3, padding=1),
        nn.GroupNorm(8 if c_out % 8 == 0 else 1, c_out),
        nn.ReLU(),
    )


class ImageBackbone(nn.Module):
    def __init__(self, config: VADv2Config):
        super().__init__()
        chans = (config.image_history, *config.cnn_channels)
        self.stages = nn.Sequential(*(_conv_block(a, b) for a, b in zip(chans[:-1], chans[1:], strict=True)))
        self.proj = nn.Conv2d(chans[-1], config.d_model, 1)
        fh, fw = config.feature_map_shape
        self.pos = nn.Parameter(torch.randn(1, fh * fw, config.d_model) * 0.02)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, history, H, W) uint8 or float in [0, 255] -> image tokens (B, h*w, D)."""
        x = self.proj(self.stages(images.float() / 255.0))  # (B, D, h, w)
        return x.flatten(2).transpose(1, 2) + self.pos  # (B, h*w, D)


class QueryLayer(nn.Module):
    """Self-attention among the instance queries (so they can split the instances between them),
    then a decoder stage reading the image tokens."""

    def __init__(self, config: VADv2Config):
        super().__init__()
        self.self_attn = CrossAttention(config)
        self.norm = nn.LayerNorm(config.d_model)
        self.read = DecoderStage(config)

    def forward(self, x: torch.Tensor, image_tokens: torch.Tensor, image_mask: torch.Tensor) -> torch.Tensor:
        x = self.norm(x + self.self_attn(x, x, torch.ones(x.shape[:2], dtype=torch.bool, device=x.device)))
        return self.read(x, image_tokens, image_mask)


class QueryTokens(nn.Module):
    """Learned instance queries that read the image tokens (DETR-style decoder layers)."""

    def __init__(self, config: VADv2Config, num_queries: int):
        super().__init__()
        self.queries = nn.Parameter(torch.randn(1, num_queries, config.d_model) * 0.02)
        self.layers = nn.ModuleList(QueryLayer(config) for _ in range(config.scene_encoder_layers))

    def forward(self, image_tokens: torch.Tensor, image_mask: torch.Tensor) -> torch.Tensor:
        x = self.queries.expand(image_tokens.shape[0], -1, -1)  # (B, Q, D)
        for layer in self.layers:
            x = layer(x, image_tokens, image_mask)
        return x


class AgentHead(nn.Module):
    """Agent tokens -> existence logit, box, velocity and K future motion modes."""

    def __init__(self, config: VADv2Config):
        super().__init__()
        d, k, t = config.d_model, config.agent_motion_modes, config.num_waypoints
        self.k, self.t = k, t
        self.cls = nn.Linear(d, 1)
        # box: x, y (ego frame, POS_SCALE m), length, width (m), cos, sin of heading; then vx, vy (m/s / POS_SCALE)
        self.box = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, 8))
        self.motion = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, k * (t * 2 + 1)))

    def forward(self, tokens: torch.Tensor) -> dict[str, torch.Tensor]:
        b, q, _ = tokens.shape
        box = self.box(tokens)
        motion = self.motion(tokens).view(b, q, self.k, self.t * 2 + 1)  # (B, Q, K, T*2+1)
        return {
            "agent_logits": self.cls(tokens).squeeze(-1),  # (B, Q)
            "agent_boxes": torch.cat([box[..., :2] * POS_SCALE, box[..., 2:6]], -1),  # (B, Q, 6)
            "agent_velocity": box[..., 6:8] * POS_SCALE,  # (B, Q, 2) m/s, ego frame
            # future positions relative to the agent's current position, metres
            "agent_motion": motion[..., :-1].reshape(b, q, self.k, self.t, 2) * POS_SCALE,  # (B, Q, K, T, 2)
            "agent_mode_logits": motion[..., -1],  # (B, Q, K)
        }


class MapHead(nn.Module):
    """Map tokens -> class logits and a polyline of P points (ego frame, metres)."""

    def __init__(self, config: VADv2Config):
        super().__init__()
        d = config.d_model
        self.p = config.map_points
        self.cls = nn.Linear(d, len(config.map_classes))
        self.points = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, self.p * 2))

    def forward(self, tokens: torch.Tensor) -> dict[str, torch.Tensor]:
        b, q, _ = tokens.shape
        return {
            "map_logits": self.cls(tokens),  # (B, Q, C)
            "map_points": self.points(tokens).view(b, q, self.p, 2) * POS_SCALE,  # (B, Q, P, 2)
        }


class SceneEncoder(nn.Module):
    def __init__(self, config: VADv2Config):
        super().__init__()
        self.backbone = ImageBackbone(config)
        self.agent_queries = QueryTokens(config, config.group_size("agent"))
        self.map_queries = QueryTokens(config, config.group_size("map"))
        self.agent_head = AgentHead(config)
        self.map_head = MapHead(config)

    def forward(self, images: torch.Tensor) -> tuple[SceneTokens, dict[str, torch.Tensor]]:
        """images (B, history, H, W) -> (scene tokens, scene-token predictions)."""
        image = self.backbone(images)
        image_mask = torch.ones(image.shape[:2], dtype=torch.bool, device=image.device)
        agent = self.agent_queries(image, image_mask)
        map_ = self.map_queries(image, image_mask)
        tokens = {"map": map_, "agent": agent, "image": image}
        masks = {k: torch.ones(v.shape[:2], dtype=torch.bool, device=v.device) for k, v in tokens.items()}
        return SceneTokens(tokens, masks), {**self.agent_head(agent), **self.map_head(map_)}
