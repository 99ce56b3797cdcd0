"""`vadv2-eval closed-loop`: drive highway-env with the planner in the loop.

Every 0.5 s (the rate the model was trained at) the sensor stack, ego state and navigation go to
the planner, through the real service (`--url`, via the SDK) or in-process through the service's
own pipeline (`--model-dir`); the ego follows the chosen trajectory with pure pursuit on steering
and a proportional speed loop at the 10 Hz simulation rate. The rule-based planner is highway-env's
IDM + MOBIL, the same driver that produced the demonstrations.

Policies, all on the same seeds:
    expert          IDM + MOBIL drives throughout (the reference; also the route each seed measures)
    oracle          at every planning step, the expert's trajectory from the *current* state (a copy
                    of the road stepped 3 s), followed like any learned plan: proof that the loop
                    scores a perfect planner, and the DAgger labeller
    deterministic   the regression baseline's single trajectory (PyTorch checkpoint, --baseline)
    vadv2           the top-1 of the distribution
    vadv2-switch    below the confidence threshold the rule-based planner drives that step
    vadv2-filter    the service's rule filter drops proposals hitting predicted agents or leaving
                    predicted lanes; the rule-based planner drives if every proposal conflicts

The first image_history - 1 steps are driven by the expert in every policy: the sensor needs a
full frame history, as in training. Metrics follow CARLA's leaderboard in spirit: route completion
RC = (progress made on the road) / (the expert's progress on the same seed), capped at 1; the
infraction score multiplies 0.60 per collision (CARLA's vehicle-collision penalty; highway-env ends
the episode at a crash) and 0.65 per excursion off the road (CARLA's penalty for hitting the
static layout, which is what leaving a real road means; NAVSIM's drivable-area compliance zeroes
the score instead); driving score DS = RC x IS. Rates carry 95 % Wilson intervals.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import multiprocessing
import signal
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from .config import VADv2Config

log = logging.getLogger("vadv2.eval")

POLICIES = ("expert", "oracle", "deterministic", "vadv2", "vadv2-switch", "vadv2-filter")
# The oracle perturbed now and then: a data-collection driver (vadv2-data --driver dart), not scored.
DRIVERS = (*POLICIES, "dart")
# vadv2-data uses train 0+, val 1,000,000+, test 2,000,000+: closed loop gets ranges of its own.
SEED_BASE = {"val": 3_000_000, "test": 4_000_000}
COLLISION_PENALTY = 0.60
OFFROAD_PENALTY = 0.65  # per excursion off the road
LOOKAHEAD_S = 1.0  # pure pursuit aims at where the plan is this far ahead in time
SPEED_LOOKAHEAD_S = 0.5  # the speed loop tracks the plan's speed this far ahead
SPEED_GAIN = 2.0  # 1/s: acceleration per m/s of speed error
MAX_ACCEL, MAX_STEER = 5.0, math.pi / 4  # highway-env's ContinuousAction ranges
TOP_K = 5


@dataclass
class Proposal:
    """One planning step's answer. trajectories (K, T, 2): ego frame at planning time, ranked."""

    trajectories: np.ndarray
    probabilities: np.ndarray
    confidence: float  # top-1 probability of the full distribution (1 for the deterministic planner)
    fallback: bool  # hand this step to the rule-based planner
    latency_ms: float


def proposal_from_body(body: dict, latency_ms: float) -> Proposal:
    """A /plan response body (JSON form) -> Proposal; the service and the in-process path share it."""
    ranked = body["trajectories"]
    return Proposal(
        trajectories=np.array([[[w["x"], w["y"]] for w in t["waypoints"]] for t in ranked], np.float32),
        probabilities=np.array([t["probability"] for t in ranked], np.float32),
        confidence=float(body["confidence"]["top1"]),
        fallback=body["decision"]["planner"] == "fallback",
        latency_ms=latency_ms,
    )


class ServicePlanner:
    """The planner behind a running vadv2-serve, called through the SDK."""

    def __init__(self, url: str):
        from vadv2_client import PlannerClient

        self.client = PlannerClient(url, timeout=30.0)

    def plan(self, images, ego_state, navi, threshold: float, rule_filter: bool) -> Proposal:
        start = time.perf_counter()
        plan = self.client.plan_images(images, [float(v) for v in ego_state], navi, top_k=TOP_K,
                                       confidence_threshold=threshold, rule_filter=rule_filter)  # fmt: skip
        return proposal_from_body(plan.raw, (time.perf_counter() - start) * 1000.0)


class ModelDirPlanner:
    """An exported model run in-process by the service's own engine and pipeline (no HTTP)."""

    def __init__(self, model_dir: Path, threads: int):
        from vadv2.service.engine import Engine
        from vadv2.service.settings import Settings

        self.settings = Settings(model_dir=model_dir, threads=threads)
        self.engine = Engine(Path(model_dir), threads)
        self.engine.warm_up(1)

    def plan(self, images, ego_state, navi, threshold: float, rule_filter: bool) -> Proposal:
        from vadv2.service.pipeline import decode, encode, run_batch
        from vadv2.service.protocol import PlanRequest

        start = time.perf_counter()
        req = PlanRequest(navi=navi, ego_state=[float(v) for v in ego_state], top_k=TOP_K,
                          confidence_threshold=threshold, rule_filter=rule_filter)  # fmt: skip
        job = decode(req, {"images": images}, self.engine.info, self.settings, time.monotonic())
        row = run_batch(self.engine, [job])[0]
        body = encode(job, row, self.engine.info, time.monotonic()).model_dump()
        return proposal_from_body(body, (time.perf_counter() - start) * 1000.0)


class CheckpointPlanner:
    """A PyTorch checkpoint (the deterministic baseline is evaluated this way: it is not exported)."""

    def __init__(self, checkpoint: Path, threads: int):
        import torch

        from .checkpoint import load_checkpoint
        from .features import FeatureSpec

        torch.set_num_threads(max(threads, 1))
        self.model = load_checkpoint(checkpoint)[0].float().eval()
        self.spec = FeatureSpec.from_config(self.model.config)

    def plan(self, images, ego_state, navi, threshold: float, rule_filter: bool) -> Proposal:
        import torch

        if rule_filter:
            raise ValueError("the rule filter runs in the service: use --model-dir or --url for vadv2-filter")
        start = time.perf_counter()
        f = self.spec.build_batch(images[None], np.array([navi]), np.asarray(ego_state, np.float32)[None])
        trajs, probs = self.model.plan(
            *(torch.from_numpy(f[k]) for k in ("images", "navi", "ego_state")), top_k=TOP_K
        )
        p = probs[0].numpy()
        return Proposal(
            trajs[0].numpy(), p, float(p[0]), float(p[0]) < threshold, (time.perf_counter() - start) * 1000.0
        )


# ------------------------------------------------------------------------------- the ego and its controller


def plan_to_world(trajectory: np.ndarray, position: np.ndarray, heading: float, dt: float) -> np.ndarray:
    """(T, 2) ego-frame waypoints (x forward, y left) -> (T + 1, 3) rows of (t, x, y) in
    highway-env's world frame (y to the right), starting at the current pose at t = 0."""
    c, s = math.cos(heading), math.sin(heading)
    x, y_right = trajectory[:, 0], -trajectory[:, 1]
    world = np.stack([position[0] + x * c - y_right * s, position[1] + x * s + y_right * c], -1)  # (T, 2)
    t = np.arange(len(trajectory) + 1) * dt
    return np.column_stack([t, np.vstack([position, world])])


def plan_point(plan: np.ndarray, t: float) -> np.ndarray:
    """Position on a (t, x, y) plan at time t; beyond the last waypoint, the last segment goes on."""
    if t <= plan[-1, 0]:
        return np.array([np.interp(t, plan[:, 0], plan[:, 1]), np.interp(t, plan[:, 0], plan[:, 2])])
    a, b = plan[-2], plan[-1]
    return b[1:] + (b[1:] - a[1:]) * (t - b[0]) / (b[0] - a[0])


def pursue(
    position: np.ndarray, heading: float, speed: float, length: float, plan: np.ndarray, t: float
) -> dict:
    """Pure pursuit on highway-env's centre-referenced kinematic bicycle, plus a P speed loop.

    The centre's path curvature is sin(beta) / (L/2) with beta = atan(tan(delta) / 2); pure pursuit
    asks for curvature 2 sin(alpha) / L_d towards the lookahead point."""
    target = plan_point(plan, t + LOOKAHEAD_S)
    d = target - position
    dist = float(np.hypot(*d))
    if dist < 1e-3:
        steering = 0.0
    else:
        alpha = math.atan2(d[1], d[0]) - heading
        curvature = 2.0 * math.sin(alpha) / dist
        beta = math.asin(float(np.clip(curvature * length / 2.0, -1.0, 1.0)))
        steering = math.atan(2.0 * math.tan(beta))
    ahead = t + SPEED_LOOKAHEAD_S
    plan_speed = float(np.hypot(*(plan_point(plan, ahead + 0.25) - plan_point(plan, ahead - 0.25)))) / 0.5
    accel = SPEED_GAIN * (plan_speed - speed)
    return {
        "steering": float(np.clip(steering, -MAX_STEER, MAX_STEER)),
        "acceleration": float(np.clip(accel, -MAX_ACCEL, MAX_ACCEL)),
    }


@functools.cache
def _loop_ego_class():
    """LoopEgo subclasses highway-env's IDMVehicle, imported only where the simulator runs; the
    class is built once per process, not once per episode."""
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.kinematics import Vehicle

    class LoopEgo(IDMVehicle):
        """Drives by IDM + MOBIL (the rule-based planner) unless it holds a plan to follow, and
        records what the metrics need at every simulation step."""

        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.plan: np.ndarray | None = None  # (T + 1, 3) (t, x, y) world frame, from plan_start
            self.plan_start = 0.0
            self.clock = 0.0
            self.scoring = False  # metrics count from the first planning step (after the warm-up)
            self.progress = 0.0  # m along the lanes, on the road
            self.offroad_s = 0.0
            self.offroad_events = 0  # separate excursions off the road (each is an infraction)
            self.was_on_road = True
            self.trace: list[tuple[float, float, float]] = []  # (t, speed, heading) per step

        def follow(self, plan: np.ndarray | None) -> None:
            if plan is None and self.plan is not None:
                # Handing back to MOBIL: it must start from the lane we are in, not the one it
                # last chose.
                self.target_lane_index = self.lane_index
            self.plan, self.plan_start = plan, self.clock

        def act(self, action=None):
            if self.plan is None or self.crashed:
                return super().act()
            # MOBIL keeps deciding while a plan is followed, else its lane-change intent goes
            # stale and the oracle (a copy of this vehicle) would plan from an old decision.
            self.follow_road()
            if self.enable_lane_change:
                self.change_lane_policy()
            Vehicle.act(self, pursue(self.position, self.heading, self.speed, self.LENGTH, self.plan,
                                     self.clock - self.plan_start))  # fmt: skip

        def step(self, dt: float) -> None:
            lane, before, was_crashed = self.lane, self.position.copy(), self.crashed
            super().step(dt)
            self.clock += dt
            if was_crashed or not self.scoring:
                return
            if self.on_road:
                self.progress += float(
                    lane.local_coordinates(self.position)[0] - lane.local_coordinates(before)[0]
                )
            else:
                self.offroad_events += self.was_on_road
                self.offroad_s += dt
            self.was_on_road = self.on_road
            self.trace.append((self.clock, float(self.speed), float(self.heading)))

    return LoopEgo


# ------------------------------------------------------------------------------------------ episodes


@dataclass
class Episode:
    policy: str
    threshold: float
    scene: str
    seed: int
    crashed: bool
    crash_time_s: float | None
    crash_partner_xy: list[float] | None  # where the vehicle we hit was, ego frame (x forward, y left), m
    offroad_s: float
    offroad_events: int  # separate excursions off the road
    progress_m: float
    duration_s: float
    planning_steps: int
    fallback_steps: int
    mean_abs_jerk: float  # m/s^3
    mean_abs_lat_accel: float  # m/s^2
    p95_abs_lat_accel: float
    latency_ms: list[float]


def comfort(trace: list[tuple[float, float, float]]) -> tuple[float, float, float]:
    """(mean |jerk|, mean and 95th percentile |lateral acceleration|) from the per-step trace.
    highway-env's kinematic model lets IDM's lane-keeping snap the heading within one step (tens
    of m/s^2 for 0.1 s), so a percentile says more than the maximum."""
    if len(trace) < 4:
        return 0.0, 0.0, 0.0
    t, v, h = (np.array(c) for c in zip(*trace, strict=True))
    dt = np.diff(t)
    accel = np.diff(v) / dt
    jerk = np.diff(accel) / dt[1:]
    lat = v[1:] * np.diff(h) / dt
    return float(np.abs(jerk).mean()), float(np.abs(lat).mean()), float(np.percentile(np.abs(lat), 95))


@dataclass
class LoopSettings:
    duration: float
    env_config: dict
    planner: str  # "url:<URL>" or "dir:<model dir>"
    baseline: str | None
    threads: int


_PLANNERS: dict[str, object] = {}


def get_planner(policy: str, settings: LoopSettings):
    """Planners are created once per process and reused across episodes."""
    key = "baseline" if policy == "deterministic" else "vadv2"
    if key not in _PLANNERS:
        if key == "baseline":
            if not settings.baseline:
                raise ValueError("the deterministic policy needs --baseline CHECKPOINT")
            _PLANNERS[key] = CheckpointPlanner(Path(settings.baseline), settings.threads)
        elif settings.planner.startswith("url:"):
            _PLANNERS[key] = ServicePlanner(settings.planner[4:])
        else:
            _PLANNERS[key] = ModelDirPlanner(Path(settings.planner[4:]), settings.threads)
    return _PLANNERS[key]


class Perturber:
    """DART-style noise on the oracle: now and then, for 1-3 planning steps, the car follows the
    oracle's plan shifted sideways and stretched in speed, so it visits off-centre, off-heading
    and off-speed states; the oracle's labels from those states teach the way back."""

    RATE = 0.2  # chance per planning step that a perturbation starts
    MAX_OFFSET = 2.5  # m, lateral shift reached at the last waypoint
    SPEED_SCALE = (0.8, 1.2)

    def __init__(self, rng: np.random.Generator):
        self.rng, self.left, self.offset, self.scale = rng, 0, 0.0, 1.0

    def __call__(self, trajectory: np.ndarray) -> np.ndarray:
        if self.left == 0 and self.rng.random() < self.RATE:
            self.left = int(self.rng.integers(1, 4))
            self.offset = float(self.rng.uniform(-self.MAX_OFFSET, self.MAX_OFFSET))
            self.scale = float(self.rng.uniform(*self.SPEED_SCALE))
        if self.left == 0:
            return trajectory
        self.left -= 1
        out = trajectory.copy()
        out[:, 1] += self.offset * np.linspace(1.0, len(out), len(out)) / len(out)  # (T,) ramp
        out[:, 0] *= self.scale
        return out


def run_episode(
    policy: str, threshold: float, scene: str, seed: int, settings: LoopSettings, config: VADv2Config,
    recorder: list | None = None, labeller=None,
) -> Episode:  # fmt: skip
    """One episode. With `recorder`, each planning step's rendered frame and proposals are appended.
    With `labeller`, it is called at every planning step before the car moves, as
    labeller(env, frames, oracle) with the frames so far and the oracle's `expert_plan` from the
    current state (the DAgger collector records visited states this way)."""
    from .data import highway as hw

    env = hw.make_env(
        scene, config, settings.duration, settings.env_config, "rgb_array" if recorder is not None else None
    )
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    ego = hw.install_expert(env, rng, cls=_loop_ego_class())
    base = env.unwrapped
    base.observation_type.observe()  # re-render with the new ego as observer, as vadv2-data does
    planner = None if policy in ("expert", "oracle", "dart") else get_planner(policy, settings)
    perturb = Perturber(np.random.default_rng([seed, 1])) if policy == "dart" else None
    frames, latency = [], []
    steps = fallbacks = 0
    done = False
    while not done:
        base.enable_auto_render = False
        frames.append(hw.frames_to_sensor(base.observation_type.obs)[-1].copy())
        proposal = None
        ego.scoring = len(frames) >= config.image_history
        if ego.scoring and (labeller is not None or policy in ("oracle", "dart")):
            start = time.perf_counter()
            oracle = hw.expert_plan(env, config.num_waypoints, config.dt)
            oracle_ms = (time.perf_counter() - start) * 1000.0
            if labeller is not None:
                labeller(env, frames, oracle)
            if policy != "expert" and planner is None:
                plan = oracle[0] if perturb is None else perturb(oracle[0])
                proposal = Proposal(plan[None], np.ones(1, np.float32), 1.0, False, oracle_ms)
        if planner is not None and ego.scoring:
            proposal = planner.plan(
                np.stack(frames[-config.image_history :]), hw.ego_state(ego), 0,  # 0: follow_lane
                threshold if policy == "vadv2-switch" else 0.0, policy == "vadv2-filter",
            )  # fmt: skip
        if proposal is not None:
            steps += 1
            fallbacks += proposal.fallback
            latency.append(proposal.latency_ms)
            learned = not proposal.fallback
            ego.follow(
                plan_to_world(proposal.trajectories[0], ego.position, ego.heading, config.dt)
                if learned
                else None
            )
        if recorder is not None:
            recorder.append(_snapshot(env, ego, proposal, config.dt))
        _, _, terminated, truncated, _ = env.step(None)
        # merge-v0 has no step cap and ignores `duration`: the loop enforces it for every env.
        done = terminated or truncated or ego.crashed or ego.clock >= settings.duration - 1e-6
    partner = _crash_partner(env, ego) if ego.crashed else None
    env.close()
    jerk, lat_mean, lat_p95 = comfort(ego.trace)
    return Episode(
        policy=policy, threshold=threshold, scene=scene, seed=seed, crashed=bool(ego.crashed),
        crash_time_s=round(ego.clock, 2) if ego.crashed else None, crash_partner_xy=partner,
        offroad_s=round(ego.offroad_s, 2), offroad_events=ego.offroad_events,
        progress_m=round(ego.progress, 2), duration_s=round(ego.clock, 2), planning_steps=steps,
        fallback_steps=int(fallbacks), mean_abs_jerk=jerk, mean_abs_lat_accel=lat_mean, p95_abs_lat_accel=lat_p95,
        latency_ms=[round(x, 2) for x in latency],
    )  # fmt: skip


def _crash_partner(env, ego) -> list[float] | None:
    """Ego-frame position of the nearest other crashed vehicle: in front means we ran into it
    (speed control), beside means a lane change cut it off, behind means it ran into us."""
    from .data.highway import to_ego

    others = [v for v in env.unwrapped.road.vehicles if v is not ego and v.crashed]
    if not others:
        return None
    near = min(others, key=lambda v: float(np.hypot(*(v.position - ego.position))))
    return [
        round(float(c), 2)
        for c in to_ego(np.asarray(near.position), np.asarray(ego.position), float(ego.heading))
    ]


def _episode_job(args: tuple) -> dict:
    policy, threshold, scene, seed, settings, config_dict = args
    return asdict(run_episode(policy, threshold, scene, seed, settings, VADv2Config.from_dict(config_dict)))


# ------------------------------------------------------------------------------------------- metrics


def wilson(successes: int, n: int, z: float = 1.96) -> list[float]:
    """95 % Wilson score interval of a rate: sound at 0 and 1 too, where the normal one collapses."""
    if n == 0:
        return [0.0, 1.0]
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [round(max(centre - half, 0.0), 4), round(min(centre + half, 1.0), 4)]


def infraction_score(e: dict) -> float:
    return COLLISION_PENALTY ** int(e["crashed"]) * OFFROAD_PENALTY ** e["offroad_events"]


def summarize(episodes: list[dict], reference: dict[tuple[str, int], float]) -> dict:
    """Aggregate one policy's episodes. `reference`: (scene, seed) -> the expert's progress."""
    rc = [
        min(e["progress_m"] / max(reference.get((e["scene"], e["seed"]), e["progress_m"]), 1.0), 1.0)
        for e in episodes
    ]
    score = [infraction_score(e) for e in episodes]
    km = sum(e["progress_m"] for e in episodes) / 1000.0
    n = len(episodes)
    crashes = sum(e["crashed"] for e in episodes)
    offroad = sum(e["offroad_s"] > 0 for e in episodes)
    steps = sum(e["planning_steps"] for e in episodes)
    lat = np.array([x for e in episodes for x in e["latency_ms"]])
    return {
        "episodes": n,
        "collision_rate": crashes / n,
        "collision_rate_ci95": wilson(crashes, n),
        "collisions_per_km": crashes / km if km else None,
        "offroad_rate": offroad / n,
        "offroad_rate_ci95": wilson(offroad, n),
        "offroad_events_per_km": sum(e["offroad_events"] for e in episodes) / km if km else None,
        "offroad_s_per_km": sum(e["offroad_s"] for e in episodes) / km if km else None,
        "progress_m": float(np.mean([e["progress_m"] for e in episodes])),
        "km": km,
        "route_completion": float(np.mean(rc)),
        "infraction_score": float(np.mean(score)),
        "driving_score": float(np.mean(np.array(rc) * np.array(score))),
        "mean_abs_jerk": float(np.mean([e["mean_abs_jerk"] for e in episodes])),
        "mean_abs_lat_accel": float(np.mean([e["mean_abs_lat_accel"] for e in episodes])),
        "p95_abs_lat_accel": float(np.mean([e["p95_abs_lat_accel"] for e in episodes])),
        "fallback_rate": sum(e["fallback_steps"] for e in episodes) / steps if steps else 0.0,
        "latency_ms_p50": float(np.median(lat)) if len(lat) else None,
        "latency_ms_p95": float(np.percentile(lat, 95)) if len(lat) else None,
    }


def recommend_threshold(study: list[dict], max_fallback: float = 0.10) -> float | None:
    """The threshold with the fewest collisions among those handing at most `max_fallback` of the
    steps to the rule-based planner (ties: the higher driving score). Run it on the val split:
    choosing on test seeds would tune on them."""
    allowed = [r for r in study if r["fallback_rate"] <= max_fallback]
    if not allowed:
        return None
    return min(allowed, key=lambda r: (r["collision_rate"], -r["driving_score"]))["threshold"]


def targets(policies: dict) -> dict:
    """Issue 12's targets, checked where the policies they compare were run."""
    out = {}
    ex, orc, sw, top1, det = (
        policies.get(k) for k in ("expert", "oracle", "vadv2-switch", "vadv2", "deterministic")
    )
    if ex and orc:
        out["oracle_no_collision_no_offroad_progress_ge_97pct"] = (
            orc["collision_rate"] == 0
            and orc["offroad_rate"] == 0
            and orc["progress_m"] >= 0.97 * ex["progress_m"]
        )
    if top1:
        out["vadv2_collisions_le_5pct"] = top1["collision_rate"] <= 0.05
        out["vadv2_offroad_le_5pct"] = top1["offroad_rate"] <= 0.05
        out["vadv2_rc_ge_0.90"] = top1["route_completion"] >= 0.90
    if top1 and det:
        out["vadv2_driving_score_ge_1.14x_deterministic"] = (
            top1["driving_score"] >= 1.14 * det["driving_score"]
        )
    if sw:
        out["switch_collisions_le_2pct_at_fallback_le_10pct"] = (
            sw["collision_rate"] <= 0.02 and sw["fallback_rate"] <= 0.10
        )
    return out


# --------------------------------------------------------------------------------- pictures and tables

GIF_VIEW = {"screen_width": 720, "screen_height": 160, "scaling": 4.5, "centering_position": [0.2, 0.5]}


def _snapshot(env, ego, proposal: Proposal | None, dt: float) -> dict:
    """The rendered frame and the proposals in its pixels, for the GIF."""
    frame = env.render()
    surface = env.unwrapped.viewer.sim_surface
    lines = []
    if proposal is not None:
        for traj, p in zip(proposal.trajectories, proposal.probabilities, strict=True):
            world = plan_to_world(traj, ego.position, ego.heading, dt)[:, 1:]
            lines.append(([surface.pos2pix(x, y) for x, y in world], float(p)))
    return {"frame": frame, "lines": lines, "t": ego.clock, "proposal": proposal}


def write_gif(path: Path, snapshots: list[dict], title: str) -> None:
    from PIL import Image, ImageDraw

    images = []
    for snap in snapshots:
        img = Image.fromarray(snap["frame"]).convert("RGB")
        draw = ImageDraw.Draw(img)
        prop = snap["proposal"]
        top = max((p for _, p in snap["lines"]), default=1.0)
        for rank, (pix, p) in reversed(list(enumerate(snap["lines"]))):
            shade = int(255 * (1 - p / top)) if top > 0 else 255
            colour, width = ((230, 30, 30), 3) if rank == 0 else ((shade, shade, 255), 2)
            draw.line(pix, fill=colour, width=width)
        if prop is None:
            label = "expert warm-up (sensor history filling)"
        else:
            who = "rule-based (fallback)" if prop.fallback else "learned"
            label = f"top-1 p={prop.confidence:.2f}  {who}  planner {prop.latency_ms:.0f} ms"
        draw.rectangle([0, 0, img.width, 14], fill=(0, 0, 0))
        draw.text((4, 1), f"{title}  t={snap['t']:4.1f}s  {label}", fill=(255, 255, 255))
        images.append(img.quantize(colors=64))
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(path, save_all=True, append_images=images[1:], duration=250, loop=0, optimize=True)


ROWS = (
    ("collision_rate", "collisions / episode", "{:.1%}"),
    ("collisions_per_km", "collisions / km", "{:.3f}"),
    ("offroad_rate", "off-road episodes", "{:.1%}"),
    ("offroad_events_per_km", "off-road excursions / km", "{:.3f}"),
    ("progress_m", "progress (m)", "{:.0f}"),
    ("route_completion", "RC", "{:.3f}"),
    ("infraction_score", "IS", "{:.3f}"),
    ("driving_score", "DS", "{:.3f}"),
    ("mean_abs_jerk", "mean abs jerk (m/s^3)", "{:.2f}"),
    ("mean_abs_lat_accel", "mean abs lat. acc (m/s^2)", "{:.3f}"),
    ("p95_abs_lat_accel", "p95 abs lat. acc (m/s^2)", "{:.2f}"),
    ("fallback_rate", "fallback rate", "{:.1%}"),
    ("latency_ms_p50", "planner latency p50 (ms)", "{:.0f}"),
)


def markdown(report: dict) -> str:
    def fmt(m, k, f):
        v = m[k]
        if v is None:
            return "-"
        ci = m.get(f"{k}_ci95")  # rates carry their 95 % interval
        return f.format(v) + (f" [{ci[0]:.0%}, {ci[1]:.0%}]" if ci else "")

    pols = report["policies"]
    lines = ["| policy | episodes | " + " | ".join(label for _, label, _ in ROWS) + " |",
             "| --- | --- |" + " --- |" * len(ROWS)]  # fmt: skip
    for name, m in pols.items():
        label = f"{name} (threshold {report['threshold']:g})" if name == "vadv2-switch" else name
        lines.append(f"| {label} | {m['episodes']} | " + " | ".join(fmt(m, k, f) for k, _, f in ROWS) + " |")
    if report.get("threshold_study"):
        lines += ["", "Threshold study (vadv2-switch):", "",
                  "| threshold | collision rate | fallback rate | progress (m) | DS |", "| --- | --- | --- | --- | --- |"]  # fmt: skip
        for row in report["threshold_study"]:
            lines.append(f"| {row['threshold']:.3f} | {row['collision_rate']:.1%} | {row['fallback_rate']:.1%} | "
                         f"{row['progress_m']:.0f} | {row['driving_score']:.3f} |")  # fmt: skip
        rec = report.get("recommended_threshold")
        lines += ["", f"Fewest collisions at <= 10 % fallback: threshold {'none' if rec is None else rec}"]
    return "\n".join(lines) + "\n"


def plot(path: Path, report: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    study = report.get("threshold_study") or []
    fig, axes = plt.subplots(1, 2 if study else 1, figsize=(11 if study else 6, 3.6), squeeze=False)
    ax = axes[0, 0]
    names = list(report["policies"])
    x = np.arange(len(names))
    ax.bar(x - 0.2, [report["policies"][n]["driving_score"] for n in names], 0.4, label="driving score")
    ax.bar(x + 0.2, [report["policies"][n]["collision_rate"] for n in names], 0.4, label="collision rate")
    ax.set_xticks(x, names, rotation=20)
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=8)
    ax.set_title(
        f"closed loop, {report['episodes_per_policy']} {report['split']} episodes per policy", fontsize=9
    )
    if study:
        ax = axes[0, 1]
        th = [r["threshold"] for r in study]
        ax.plot(th, [r["collision_rate"] for r in study], "o-", label="collision rate")
        ax.plot(th, [r["fallback_rate"] for r in study], "s-", label="fallback rate")
        ax.plot(th, [r["driving_score"] for r in study], "^-", label="driving score")
        ax.set_xlabel("confidence threshold (top-1 probability)")
        ax.set_title("rule/learned switching", fontsize=9)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------- CLI


def _exit_on_sigterm(signum, frame):
    raise SystemExit(128 + signum)


def run(args) -> int:
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    policies = args.policies.split(",")
    unknown = [p for p in policies if p not in POLICIES]
    if unknown:
        print(f"vadv2-eval: error: unknown policies {unknown}; choose from {list(POLICIES)}", file=sys.stderr)
        return 2
    try:
        env_config = json.loads(args.env_config) if args.env_config else {}
        if not isinstance(env_config, dict):
            raise ValueError("must be a JSON object")
    except ValueError as exc:
        print(f"vadv2-eval: error: --env-config: {exc}", file=sys.stderr)
        return 2
    thresholds = [float(t) for t in args.thresholds.split(",")] if args.thresholds else []
    if args.url:
        planner = f"url:{args.url}"
    else:
        from vadv2.service.settings import default_model_dir

        planner = f"dir:{args.model_dir or default_model_dir()}"
    if not 0 <= args.gif_episode < args.episodes:
        print(f"vadv2-eval: error: --gif-episode must be below --episodes ({args.episodes})", file=sys.stderr)
        return 2
    try:
        config = _model_config(args)
    except (ValueError, OSError) as exc:  # a bad model directory, or no server at --url
        print(f"vadv2-eval: error: {exc}", file=sys.stderr)
        return 2
    threshold = args.threshold
    if threshold is None:
        from vadv2.service.settings import Settings

        threshold = Settings.model_fields["confidence_threshold"].default
    settings = LoopSettings(args.duration, env_config, planner, args.baseline, args.threads)
    base = SEED_BASE[args.split] if args.seed is None else args.seed
    scenes = args.env.split(",")
    seeds = [(scenes[i % len(scenes)], base + i) for i in range(args.episodes)]
    named = list(dict.fromkeys(["expert", *policies]))  # the expert is every route's reference
    runs = [(p, threshold) for p in named]
    runs += [("vadv2-switch", t) for t in thresholds if t != threshold or "vadv2-switch" not in policies]
    jobs = [(p, t, scene, seed, settings, config.to_dict()) for p, t in runs for scene, seed in seeds]
    log.info("%d episodes (%d seeds x %d runs) on %d workers", len(jobs), len(seeds), len(runs), args.workers)
    start = time.time()
    results = []
    try:
        if args.workers <= 1:
            for i, job in enumerate(jobs, 1):
                results.append(_episode_job(job))
                _progress(i, len(jobs), results[-1], start)
        else:
            pool = ProcessPoolExecutor(args.workers)
            try:
                for i, res in enumerate(pool.map(_episode_job, jobs), 1):
                    results.append(res)
                    _progress(i, len(jobs), res, start)
            except BaseException:
                # SIGTERM or Ctrl-C: queued episodes are dropped and running ones stopped now,
                # not after the whole queue drained.
                pool.shutdown(wait=False, cancel_futures=True)
                for child in multiprocessing.active_children():
                    child.terminate()
                raise
            pool.shutdown()
    except (ValueError, OSError) as exc:
        print(f"vadv2-eval: error: {exc}", file=sys.stderr)
        return 2
    reference = {(e["scene"], e["seed"]): e["progress_m"] for e in results if e["policy"] == "expert"}
    by_run: dict[tuple[str, float], list[dict]] = {}
    for e in results:
        by_run.setdefault((e["policy"], e["threshold"]), []).append(e)
    report = {
        "split": args.split, "seed_base": base, "episodes_per_policy": args.episodes, "scenes": scenes,
        "env_config": env_config, "duration_s": args.duration, "planner": planner, "baseline": args.baseline,
        "threshold": threshold, "wall_s": round(time.time() - start, 1),
        "policies": {p: summarize(by_run[(p, threshold)], reference) for p in named},
    }  # fmt: skip
    if thresholds:
        study = sorted(set(thresholds) | ({threshold} if "vadv2-switch" in policies else set()))
        report["threshold_study"] = [
            {"threshold": t, **summarize(by_run[("vadv2-switch", t)], reference)} for t in study
        ]
        report["recommended_threshold"] = recommend_threshold(report["threshold_study"])
    report["targets"] = targets(report["policies"])
    if args.gif:
        recorder: list = []
        scene, seed = seeds[args.gif_episode]
        run_episode(args.gif_policy, threshold, scene, seed, settings_for_gif(settings), config, recorder)
        write_gif(Path(args.gif), recorder, f"{args.gif_policy} {scene} seed {seed}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1) + "\n")
    # Per-episode records are large: beside the summary, for analysis, not for the model folder.
    out.with_suffix(".episodes.json").write_text(json.dumps(results) + "\n")
    out.with_suffix(".md").write_text(markdown(report))
    plot(out.with_suffix(".png"), report)
    print(markdown(report))
    log.info(
        "wrote %s (+ .episodes.json, .md, .png) in %.0f s; targets %s",
        out,
        time.time() - start,
        report["targets"],
    )
    return 0


def settings_for_gif(settings: LoopSettings) -> LoopSettings:
    return replace(settings, env_config={**settings.env_config, **GIF_VIEW})


def _model_config(args) -> VADv2Config:
    """The sensor layout the planner expects, from the model it will call."""
    if args.url:
        from vadv2_client import PlannerClient

        try:
            with PlannerClient(args.url) as client:
                return VADv2Config.from_dict(client.model_info()["config"])
        except Exception as exc:  # the network boundary: refused, timed out, not a vadv2-serve
            raise ValueError(f"{args.url}: {exc}") from None
    from vadv2.service.engine import load_manifest
    from vadv2.service.settings import default_model_dir

    return VADv2Config.from_dict(
        load_manifest(Path(args.model_dir or default_model_dir())).manifest["config"]
    )


def _progress(i: int, n: int, e: dict, start: float) -> None:
    log.info("[%d/%d] %s t=%.2f %s seed %d: %s, %.0f m, fallback %d/%d (%.0f s)", i, n, e["policy"], e["threshold"],
             e["scene"], e["seed"], "CRASH" if e["crashed"] else "ok", e["progress_m"], e["fallback_steps"],
             e["planning_steps"], time.time() - start)  # fmt: skip
