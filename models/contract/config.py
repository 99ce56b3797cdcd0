"""The one typed configuration of a VADv2 model.

Every module's constructor takes this object. It is stored inside checkpoints and export
manifests as plain JSON (`to_dict` / `from_dict`), so it holds only numbers, strings and tuples.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from numbers import Integral, Real

# CARLA's high-level route commands (VOID dropped); highway-env scenes use follow_lane and the
# lane-change commands, intersections the turns.
NAVI_CLASSES = (
    "follow_lane",
    "turn_left",
    "go_straight",
    "turn_right",
    "change_lane_left",
    "change_lane_right",
)

# Ego state as a vehicle's CAN bus reports it, in the ego frame (x forward, y left).
EGO_STATE_FIELDS = (
    "speed",  # m/s, along the heading
    "accel_x",  # m/s^2, longitudinal
    "accel_y",  # m/s^2, lateral (left positive)
    "yaw_rate",  # rad/s, counter-clockwise positive
    "steering",  # rad, front-wheel angle, left positive
)


def _is_int(value) -> bool:
    return isinstance(value, Integral) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, Real) and not isinstance(value, bool)


def _is_finite(value) -> bool:
    return _is_number(value) and math.isfinite(value)


@dataclass(frozen=True)
class SceneGroup:
    """One kind of scene token. `size` is the number of tokens the scene encoder emits; the
    planner itself accepts any number (dynamic M) with a padding mask."""

    name: str
    size: int


@dataclass(frozen=True)
class VADv2Config:
    # Planning vocabulary (paper Sec. 3.2): N trajectories of T waypoints, dt apart.
    vocab_size: int = 4096
    num_waypoints: int = 6
    dt: float = 0.5
    # Transformer width, heads and feed-forward size of the cascaded decoder.
    d_model: int = 256
    num_heads: int = 8
    ffn_dim: int = 512
    # Each layer cascades once over every non-empty scene-token group.
    num_decoder_layers: int = 1
    dropout: float = 0.0
    # L of Eq. 2. Because the exponent is 2*pi*j/L, only the first ~L/12 frequencies vary over
    # +-100 m; 64 keeps a fine ladder of wavelengths in that band.
    num_frequencies: int = 64
    # Eq. 2's frequency ladder: "paper" (as printed) or "vad" (the official code's); see
    # planning_token.sinusoidal_encoding. "vad" because it measured better on validation: same data,
    # seed, vocabulary and schedule, after 730 steps, distribution NLL 2.33 vs 2.43 and top-1 L2 at
    # 3 s 0.61 vs 0.65 m (the paper's ladder leaves 1,361 of 1,536 channels nearly constant over the
    # vocabulary; VAD's, 220). The shipped default model was trained before that and says "paper".
    token_encoding: str = "vad"
    navi_classes: tuple[str, ...] = NAVI_CLASSES
    ego_state_fields: tuple[str, ...] = EGO_STATE_FIELDS
    # highway-env has no traffic lights or stop signs, so the traffic-element group is empty by
    # default; a non-zero size adds its decoder stage.
    scene_groups: tuple[SceneGroup, ...] = (
        SceneGroup("map", 16),
        SceneGroup("agent", 16),
        SceneGroup("traffic_element", 0),
        SceneGroup("image", 48),
    )
    # "probabilistic" (VADv2) or "deterministic" (the paper's regression ablation).
    planner: str = "probabilistic"
    # Vocabulary entries scored per training batch, best matches always included (the released
    # VADv2 head trains on 256 sampled anchors and tests on all 4096). 0 scores all N.
    train_vocab_subset: int = 256

    # Sensor: a stack of ego-centred top-down grayscale frames from the simulator's renderer.
    image_history: int = 4
    image_height: int = 64
    image_width: int = 192
    image_scale: float = 2.0  # pixels per metre
    cnn_channels: tuple[int, ...] = (32, 64, 128, 256)
    # Scene-token heads (agents: box, velocity, K future modes; map: polylines of P points).
    agent_motion_modes: int = 3
    map_points: int = 10
    map_classes: tuple[str, ...] = ("lane_centerline", "road_boundary")
    scene_encoder_layers: int = 1

    # Loss weights (Eq. 7 sums them with weight 1; kept explicit for ablations).
    conflict_weight: float = 1.0
    # Seconds of headway in the conflict labels: besides a box overlap, a trajectory conflicts when,
    # at its own and the agents' velocities, it would touch an agent within any of these times
    # (conflict.closes_too_fast). Empty: the paper's overlap-only labels.
    conflict_headway_s: tuple[float, ...] = ()
    # m/s^2: besides, a trajectory conflicts when it ends the horizon closing on an agent in its
    # path faster than braking this hard can absorb in the gap left (conflict.cannot_stop_behind).
    # 0: off.
    conflict_brake: float = 0.0
    agent_weight: float = 1.0
    map_weight: float = 1.0

    def __post_init__(self) -> None:
        # A manifest or checkpoint is read into this class: a bad value must be a ValueError here,
        # not a ZeroDivisionError or a silently served nonsense later.
        positive = (
            "vocab_size", "num_waypoints", "d_model", "num_heads", "ffn_dim", "num_decoder_layers",
            "num_frequencies", "image_history", "image_height", "image_width", "agent_motion_modes",
            "map_points", "scene_encoder_layers",
        )  # fmt: skip
        for name in positive:
            value = getattr(self, name)
            if not _is_int(value) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if self.vocab_size < 2:
            # One entry is no distribution, and its planning-token standardisation (a std over the
            # entries) is NaN: training on it raised deep in the loss.
            raise ValueError(f"vocab_size must be at least 2, got {self.vocab_size}")
        if not _is_int(self.train_vocab_subset) or self.train_vocab_subset < 0:
            raise ValueError(f"train_vocab_subset must be an integer >= 0, got {self.train_vocab_subset!r}")
        for name in ("dt", "image_scale"):
            value = getattr(self, name)
            if not _is_finite(value) or value <= 0:
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        for name in ("conflict_weight", "agent_weight", "map_weight", "conflict_brake"):
            value = getattr(self, name)
            if not _is_finite(value) or value < 0:
                raise ValueError(f"{name} must be a number >= 0, got {value!r}")
        for value in self.conflict_headway_s:
            if not _is_finite(value) or value <= 0:
                raise ValueError(
                    f"conflict_headway_s must hold positive seconds, got {self.conflict_headway_s!r}"
                )
        if not _is_number(self.dropout) or not 0 <= self.dropout < 1:
            raise ValueError(f"dropout must lie in [0, 1), got {self.dropout!r}")
        for name in ("navi_classes", "ego_state_fields", "map_classes"):
            value = getattr(self, name)
            if not value or not all(isinstance(v, str) and v for v in value):
                raise ValueError(f"{name} must be a non-empty list of names, got {value!r}")
        if not self.cnn_channels or not all(_is_int(c) and c > 0 for c in self.cnn_channels):
            raise ValueError(f"cnn_channels must be positive integers, got {self.cnn_channels!r}")
        if not all(_is_int(g.size) and g.size >= 0 for g in self.scene_groups):
            raise ValueError(f"scene group sizes must be integers >= 0, got {self.scene_groups!r}")
        if self.d_model % self.num_heads:
            raise ValueError(f"d_model={self.d_model} must be divisible by num_heads={self.num_heads}")
        if self.planner not in ("probabilistic", "deterministic"):
            raise ValueError(f"planner must be 'probabilistic' or 'deterministic', got {self.planner!r}")
        if self.token_encoding not in ("paper", "vad"):
            raise ValueError(f"token_encoding must be 'paper' or 'vad', got {self.token_encoding!r}")
        names = [g.name for g in self.scene_groups]
        if len(set(names)) != len(names):
            raise ValueError(f"scene group names must be unique, got {names}")
        for needed in ("map", "agent", "image"):
            if needed not in names:
                raise ValueError(f"scene_groups must contain a {needed!r} group, got {names}")
        image = self.group_size("image")
        fh, fw = self.feature_map_shape
        if image != fh * fw:
            raise ValueError(
                f"image group size {image} must equal the CNN feature map {fh}x{fw}={fh * fw} "
                f"for {self.image_height}x{self.image_width} images and {len(self.cnn_channels)} stride-2 stages"
            )

    @property
    def active_groups(self) -> tuple[SceneGroup, ...]:
        """Groups the decoder attends to, in cascade order (empty groups have no stage)."""
        return tuple(g for g in self.scene_groups if g.size > 0)

    def group_size(self, name: str) -> int:
        for g in self.scene_groups:
            if g.name == name:
                return g.size
        raise KeyError(name)

    @property
    def feature_map_shape(self) -> tuple[int, int]:
        stride = 2 ** len(self.cnn_channels)
        return self.image_height // stride, self.image_width // stride

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> VADv2Config:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown config fields {sorted(unknown)}")
        data = dict(data)
        # Configs written before the option existed were all trained with Eq. 2 as printed.
        data.setdefault("token_encoding", "paper")
        if "scene_groups" in data:
            data["scene_groups"] = tuple(
                g if isinstance(g, SceneGroup) else SceneGroup(**g) for g in data["scene_groups"]
            )
        for key, value in data.items():
            if isinstance(value, list):
                data[key] = tuple(value)
        return cls(**data)

    def replace(self, **changes) -> VADv2Config:
        return dataclasses.replace(self, **changes)


def tiny_config(**changes) -> VADv2Config:
    """A small model for tests and CI: same structure, few parameters."""
    base = dict(
        vocab_size=64,
        d_model=32,
        num_heads=4,
        ffn_dim=64,
        num_frequencies=8,
        train_vocab_subset=32,
        image_history=2,
        image_height=32,
        image_width=64,
        cnn_channels=(8, 16, 32),
        scene_groups=(
            SceneGroup("map", 4),
            SceneGroup("agent", 4),
            SceneGroup("traffic_element", 0),
            SceneGroup("image", 32),
        ),
    )
    base.update(changes)
    return VADv2Config(**base)


__all__ = ["VADv2Config", "SceneGroup", "tiny_config", "NAVI_CLASSES", "EGO_STATE_FIELDS"]
