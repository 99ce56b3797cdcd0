"""highway-env as our sensor and scene source: environment set-up, the expert ego, and reading
the scene (ego state, agents, lanes) in the ego frame.

highway-env's world frame is screen-like (+y to the driver's right, positive heading change is a
right turn). Everything leaving this module is in the ego frame: x forward, y left, metres,
radians counter-clockwise, seconds.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

# highway-env disables its viewers (and so our sensor: all-black frames) when SDL_VIDEODRIVER is
# "dummy"; SDL's "offscreen" driver needs no display either and keeps them drawing.
if os.environ.get("SDL_VIDEODRIVER", "dummy") == "dummy":
    os.environ["SDL_VIDEODRIVER"] = "offscreen"
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
# SDL turns SIGINT / SIGTERM into quit events nobody reads: a process rendering the sensor would
# ignore both.
os.environ.setdefault("SDL_NO_SIGNAL_HANDLERS", "1")

import gymnasium as gym  # noqa: E402
import highway_env  # noqa: E402,F401  (registers the environments)
from highway_env.road.lane import LineType  # noqa: E402
from highway_env.vehicle.behavior import IDMVehicle  # noqa: E402
from highway_env.vehicle.kinematics import Vehicle  # noqa: E402

from vadv2.contract.config import VADv2Config  # noqa: E402
from vadv2.contract.conflict import MAP_AHEAD  # noqa: E402

EGO_COLOR = (50, 200, 0)  # drawn the same in demonstrations and closed loop, whoever drives
SIM_FREQUENCY = 10  # Hz; a multiple of the 2 Hz policy rate, else highway-env drifts in time
POLICY_FREQUENCY = 2  # Hz: one sample per 0.5 s waypoint step
MAX_AGENTS = 16
MAX_POLYLINES = 16
AGENT_RANGE = 80.0  # m, agents this close are recorded
MAP_BEHIND = 20.0  # m of lanes recorded behind the ego; MAP_AHEAD (conflict.py) ahead

# Scene families and their variations: (env id, config overrides). Densities and lane counts vary
# so that lane changes, overtakes and merges all appear.
SCENES: dict[str, tuple[str, dict]] = {
    # Simulation cost grows as vehicles^2, so counts stay near what the 100 m view can see.
    "highway-2lane": ("highway-fast-v0", {"lanes_count": 2, "vehicles_count": 15, "vehicles_density": 1.0}),
    "highway-3lane": ("highway-fast-v0", {"lanes_count": 3, "vehicles_count": 20, "vehicles_density": 1.2}),
    "highway-4lane": ("highway-fast-v0", {"lanes_count": 4, "vehicles_count": 25, "vehicles_density": 1.5}),
    "highway-sparse": ("highway-fast-v0", {"lanes_count": 3, "vehicles_count": 12, "vehicles_density": 0.7}),
    "merge": ("merge-v0", {}),
    # Wider roads and denser traffic; highway-v0 (unlike highway-fast-v0) lets other cars crash
    # into each other, so the ego meets braking and blocked lanes too.
    "highway-5lane": ("highway-fast-v0", {"lanes_count": 5, "vehicles_count": 40, "vehicles_density": 1.5}),
    "highway-dense": ("highway-v0", {"lanes_count": 3, "vehicles_count": 50, "vehicles_density": 2.0}),
}
# Traffic denser than SCENES' on every lane count the model is meant for, where other cars crash
# too: named for recovery rounds and closed-loop studies, outside the default rotation (which the
# shipped data and the standard test seeds were made with).
DENSE_SCENES: dict[str, tuple[str, dict]] = {
    "dense-2lane": ("highway-v0", {"lanes_count": 2, "vehicles_count": 35, "vehicles_density": 2.5}),
    "dense-3lane": ("highway-v0", {"lanes_count": 3, "vehicles_count": 50, "vehicles_density": 3.0}),
    "dense-4lane": ("highway-v0", {"lanes_count": 4, "vehicles_count": 60, "vehicles_density": 2.5}),
    "dense-5lane": ("highway-v0", {"lanes_count": 5, "vehicles_count": 70, "vehicles_density": 3.0}),
}
FAMILIES = {**SCENES, **DENSE_SCENES}


# Set by make_env from the model and the loop: an override would change what the model sees or how
# often it plans while the reports still state the loop's figures.
LOOP_KEYS = ("duration", "observation", "policy_frequency", "simulation_frequency")
# highway-env ids whose ego the expert and the follower cannot drive (no lane-following ego).
UNSUPPORTED_ENVS = {"racetrack-v0": "its ego has no target lane for IDM + MOBIL", "two-way-v0": "its ego is not speed-controlled"}


def make_env(
    scene: str,
    config: VADv2Config,
    duration: float = 30.0,
    extra: dict | None = None,
    render_mode: str | None = None,
    policy_frequency: int = POLICY_FREQUENCY,
) -> gym.Env:
    """An environment whose observation is the model's sensor: a stack of ego-centred grayscale
    frames, (history, W, H) as highway-env returns it (see `frames_to_sensor`). `scene` is one of
    FAMILIES or any highway-env id; `extra` overrides its configuration. `policy_frequency` (Hz, a
    divisor of SIM_FREQUENCY) is how often env.step returns: the closed loop re-plans at it, and
    its frames are then 1 / policy_frequency apart rather than the sensor's 0.5 s."""
    env_id, overrides = FAMILIES.get(scene, (scene, {}))
    env_config = {
        **overrides,
        "simulation_frequency": SIM_FREQUENCY,
        "policy_frequency": policy_frequency,
        "duration": duration,
        "observation": {
            "type": "GrayscaleObservation",
            "observation_shape": (config.image_width, config.image_height),
            "stack_size": config.image_history,
            "weights": [0.2989, 0.5870, 0.1140],
            "scaling": config.image_scale,
            # The ego sits a quarter of the way in, so the view reaches further ahead than behind.
            "centering_position": [0.25, 0.5],
        },
        **(extra or {}),
    }
    return gym.make(env_id, config=env_config, render_mode=render_mode)


def frames_to_sensor(obs: np.ndarray) -> np.ndarray:
    """highway-env's (history, W, H) stack -> our sensor layout (history, H, W): columns run
    forward (x), rows run from the ego's left (top) to its right (bottom)."""
    return np.ascontiguousarray(np.swapaxes(obs, 1, 2))


def install_expert(env: gym.Env, rng: np.random.Generator, cls: type[IDMVehicle] = IDMVehicle) -> IDMVehicle:
    """Replace the ego with highway-env's IDM + MOBIL vehicle (or a subclass); a target speed
    above traffic makes MOBIL overtake. The route carries over from the original ego."""
    base = env.unwrapped
    expert = cls.create_from(base.vehicle)
    expert.target_speed = float(rng.uniform(24.0, 34.0))
    expert.color = EGO_COLOR
    road = base.road
    road.vehicles[road.vehicles.index(base.vehicle)] = expert
    base.vehicle = expert
    base.controlled_vehicles = [expert]
    base.observation_type.observer_vehicle = expert
    return expert


def to_ego(points: np.ndarray, origin: np.ndarray, heading: float) -> np.ndarray:
    """World points (..., 2) -> ego frame (x forward, y left) of a pose (origin, heading)."""
    c, s = np.cos(heading), np.sin(heading)
    d = points - origin
    x = d[..., 0] * c + d[..., 1] * s
    y_right = -d[..., 0] * s + d[..., 1] * c
    return np.stack([x, -y_right], axis=-1)


def ego_state(vehicle: Vehicle) -> np.ndarray:
    """(5,) in EGO_STATE_FIELDS order from the vehicle's own state and last command, as a CAN bus
    would report it; the kinematic bicycle model (centre-referenced) gives the yaw rate."""
    speed = float(vehicle.speed)
    accel = float(vehicle.action.get("acceleration", 0.0)) if vehicle.action else 0.0
    steer_right = float(vehicle.action.get("steering", 0.0)) if vehicle.action else 0.0
    beta = np.arctan(0.5 * np.tan(steer_right))
    yaw_rate_right = speed * np.sin(beta) / (vehicle.LENGTH / 2)
    yaw_rate = -yaw_rate_right
    return np.array([speed, accel, speed * yaw_rate, yaw_rate, -steer_right], dtype=np.float32)


@dataclass
class Snapshot:
    """World state of one vehicle at one step."""

    position: np.ndarray
    heading: float
    speed: float
    length: float
    width: float


def snapshot(v: Vehicle) -> Snapshot:
    return Snapshot(
        np.array(v.position, dtype=np.float64),
        float(v.heading),
        float(v.speed),
        float(v.LENGTH),
        float(v.WIDTH),
    )


def snapshot_vehicles(env: gym.Env) -> dict[int, Snapshot]:
    return {id(v): snapshot(v) for v in env.unwrapped.road.vehicles}


def nearby_agents(env: gym.Env) -> list[int]:
    base = env.unwrapped
    near = base.road.close_vehicles_to(
        base.vehicle, AGENT_RANGE, count=MAX_AGENTS, see_behind=True, sort=True
    )
    return [id(v) for v in near]


def _resample(polyline: np.ndarray, count: int) -> np.ndarray:
    seg = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    target = np.linspace(0.0, arc[-1], count)
    return np.stack([np.interp(target, arc, polyline[:, k]) for k in range(2)], axis=-1)


def map_polylines(env: gym.Env, points: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lane centrelines (class 0) and road boundaries (class 1, continuous lane edges) near the ego,
    each resampled to `points` points in the ego frame.

    Returns polylines (MAX_POLYLINES, P, 2), classes (MAX_POLYLINES,) int64, valid (MAX_POLYLINES,)
    bool, nearest first."""
    base = env.unwrapped
    ego = base.vehicle
    found: list[tuple[float, int, np.ndarray]] = []
    for lane in base.road.network.lanes_list():
        s_ego, _ = lane.local_coordinates(ego.position)
        s = np.linspace(max(s_ego - MAP_BEHIND, 0.0), min(s_ego + MAP_AHEAD, lane.length), 4 * points)
        if s[-1] - s[0] < 5.0:
            continue
        half = lane.width_at(s_ego) / 2
        lines = [(0, 0.0)]
        for side, lateral in ((0, -half), (1, half)):
            if lane.line_types[side] == LineType.CONTINUOUS_LINE:
                lines.append((1, lateral))
        for cls, lateral in lines:
            world = np.array([lane.position(si, lateral) for si in s])
            local = to_ego(world, np.asarray(ego.position), float(ego.heading))
            keep = (
                (local[:, 0] > -MAP_BEHIND - 1) & (local[:, 0] < MAP_AHEAD + 1) & (np.abs(local[:, 1]) < 30)
            )
            if keep.sum() < 2:
                continue
            local = local[keep]
            dist = float(np.min(np.linalg.norm(local, axis=1)))
            found.append((dist, cls, _resample(local, points)))
    found.sort(key=lambda f: f[0])
    polylines = np.zeros((MAX_POLYLINES, points, 2), dtype=np.float32)
    classes = np.zeros(MAX_POLYLINES, dtype=np.int64)
    valid = np.zeros(MAX_POLYLINES, dtype=bool)
    for i, (_, cls, line) in enumerate(found[:MAX_POLYLINES]):
        polylines[i], classes[i], valid[i] = line, cls, True
    return polylines, classes, valid


def agent_arrays(
    ego_pose: Snapshot, agent_ids: list[int], now: dict[int, Snapshot], future: list[dict[int, Snapshot]]
) -> dict[str, np.ndarray]:
    """Boxes, velocities and future motion of the recorded agents in the current ego frame.

    agent_boxes (A, 6): x, y, length, width, cos, sin of heading; agent_velocity (A, 2) m/s;
    agent_future (A, T, 2) positions relative to the agent's current position; masks."""
    t = len(future)
    out = {
        "agent_boxes": np.zeros((MAX_AGENTS, 6), np.float32),
        "agent_velocity": np.zeros((MAX_AGENTS, 2), np.float32),
        "agent_future": np.zeros((MAX_AGENTS, t, 2), np.float32),
        "agent_future_valid": np.zeros((MAX_AGENTS, t), bool),
        "agent_valid": np.zeros(MAX_AGENTS, bool),
    }
    origin, heading = ego_pose.position, ego_pose.heading
    for i, vid in enumerate(agent_ids[:MAX_AGENTS]):
        a = now[vid]
        pos = to_ego(a.position, origin, heading)
        rel_heading = -(a.heading - heading)
        vel_world = a.speed * np.array([np.cos(a.heading), np.sin(a.heading)])
        vel = to_ego(vel_world, np.zeros(2), heading)
        out["agent_boxes"][i] = [pos[0], pos[1], a.length, a.width, np.cos(rel_heading), np.sin(rel_heading)]
        out["agent_velocity"][i] = vel
        out["agent_valid"][i] = True
        for k, snap in enumerate(future):
            if vid in snap:
                out["agent_future"][i, k] = to_ego(snap[vid].position, origin, heading) - pos
                out["agent_future_valid"][i, k] = True
    return out


def expert_future(env: gym.Env, horizon: int, dt: float) -> tuple[list[dict[int, Snapshot]], bool]:
    """The IDM + MOBIL expert's future from the *current* state: a copy of the road is stepped
    `horizon` x `dt` seconds exactly as highway-env's own `_simulate` steps it, with the ego
    driven by IDM + MOBIL (whatever it is following in the real episode). Returns one snapshot
    per waypoint of every vehicle, keyed by the id of the *real* vehicle, and whether the copied
    ego crashed. This is the oracle planner and the DAgger labeller.

    Only the road is copied: `copy.deepcopy(env.unwrapped)` fails, the viewer holds a pygame
    Clock. Copying also copies the road's random generator, so the real episode is not disturbed."""
    import copy

    base = env.unwrapped
    road = copy.deepcopy(base.road)
    real_ids = {id(c): id(v) for c, v in zip(road.vehicles, base.road.vehicles, strict=True)}
    ego = road.vehicles[base.road.vehicles.index(base.vehicle)]
    if getattr(ego, "plan", None) is not None:
        # A closed-loop ego drives by its own IDM + MOBIL in the copy; its MOBIL decisions kept
        # running while it followed the plan, so the lane-change intent is current.
        ego.plan = None
    sim_dt = 1.0 / SIM_FREQUENCY
    futures = []
    for _ in range(horizon):
        for _ in range(round(dt / sim_dt)):
            road.act()
            road.step(sim_dt)
        futures.append({real_ids[id(v)]: snapshot(v) for v in road.vehicles if id(v) in real_ids})
    return futures, bool(ego.crashed)


def expert_plan(env: gym.Env, horizon: int, dt: float) -> tuple[np.ndarray, list[dict[int, Snapshot]], bool]:
    """`expert_future` as the model's output: (horizon, 2) ego-frame waypoints (x forward, y
    left, metres), plus the futures and the crash flag."""
    ego = env.unwrapped.vehicle
    futures, crashed = expert_future(env, horizon, dt)
    world = np.stack([f[id(ego)].position for f in futures])
    return (
        to_ego(world, np.asarray(ego.position, np.float64), float(ego.heading)).astype(np.float32),
        futures,
        crashed,
    )
