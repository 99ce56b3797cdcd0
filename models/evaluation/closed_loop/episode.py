"""One closed-loop episode: the sensor every 0.5 s, the policy's plan, the ego following it."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vadv2.contract.config import VADv2Config

from .control import Perturber, loop_ego_class, plan_to_world
from .planners import CheckpointPlanner, ModelDirPlanner, ServicePlanner, local_plan
from .report import snapshot_frame
from .scoring import comfort_score

POLICIES = ("expert", "oracle", "deterministic", "vadv2", "vadv2-switch", "vadv2-filter")
# How often the loop re-plans: the 2 Hz of the data (one plan per waypoint step) or 10 Hz, every
# simulation step, as a planner on a car runs. The sensor's frames stay 0.5 s apart at either.
PLAN_RATES = (2, 10)
# vadv2-data uses train 0+, val 1,000,000+, test 2,000,000+: closed loop gets ranges of its own.
SEED_BASE = {"val": 3_000_000, "test": 4_000_000}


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
    comfort: float  # share of the 0.1 s samples within nuPlan's comfort bounds (scoring.COMFORT_BOUNDS)
    plan_hz: int
    latency_ms: list[float]
    # (t s, top-1 p, margin, normalised entropy, conflict mass or None) at every step the learned
    # planner answered: what scoring.signal_quality reads to ask whether low confidence comes
    # before a collision.
    signals: list[list[float]]
    offroad_starts_s: list[float]


def comfort(trace: list[tuple[float, float, float]]) -> tuple[float, float, float, float]:
    """(mean |jerk|, mean and 95th percentile |lateral acceleration|, comfort score) from the
    per-step trace. highway-env's kinematic model lets IDM's lane-keeping snap the heading within
    one step (tens of m/s^2 for 0.1 s), so a percentile says more than the maximum."""
    if len(trace) < 4:
        return 0.0, 0.0, 0.0, 1.0
    t, v, h = (np.array(c) for c in zip(*trace, strict=True))
    dt = np.diff(t)
    accel = np.diff(v) / dt
    jerk = np.diff(accel) / dt[1:]
    lat = v[1:] * np.diff(h) / dt
    return (
        float(np.abs(jerk).mean()),
        float(np.abs(lat).mean()),
        float(np.percentile(np.abs(lat), 95)),
        comfort_score(t, v, h),
    )


@dataclass(frozen=True)
class PlannerSource:
    """Where the learned planner runs: a vadv2-serve at `url` (through the SDK), or the exported
    `model_dir` in this process (the service's engine and pipeline, no HTTP)."""

    url: str | None = None
    model_dir: Path | None = None

    def __post_init__(self):
        if (self.url is None) == (self.model_dir is None):
            raise ValueError("a planner source is a url or a model directory, not both or neither")

    def __str__(self) -> str:
        return f"url {self.url}" if self.url is not None else f"model directory {self.model_dir}"


@dataclass
class LoopSettings:
    duration: float
    env_config: dict
    source: PlannerSource | None  # None where no learned planner drives (expert, oracle, DART)
    baseline: str | None
    threads: int
    plan_hz: int = 2
    consistency: float = 0.0  # the learned planner's consistency_weight (per metre); 0: off
    conflict_threshold: float = 1.0  # vadv2-switch also falls back above this conflict mass; 1: never
    refine: float = 0.0  # the learned planners' refine_tolerance (m): drive the post-solver's plan; 0: off


_PLANNERS: dict[tuple, object] = {}


def get_planner(policy: str, settings: LoopSettings):
    """Planners are created once per process and reused across episodes, one per source: runs in
    one process (--workers 1) may plan against different servers or models."""
    source = settings.source
    if policy == "deterministic":
        key = ("baseline", settings.baseline, settings.threads)
    else:
        key = ("vadv2", source and source.url, source and source.model_dir, settings.threads)
    if key not in _PLANNERS:
        if key[0] == "baseline":
            if not settings.baseline:
                raise ValueError("the deterministic policy needs --baseline CHECKPOINT")
            _PLANNERS[key] = CheckpointPlanner(Path(settings.baseline), settings.threads)
        elif settings.source is None:
            raise ValueError(f"the {policy} policy needs a planner: --url or --model-dir")
        elif settings.source.url is not None:
            _PLANNERS[key] = ServicePlanner(settings.source.url)
        else:
            _PLANNERS[key] = ModelDirPlanner(settings.source.model_dir, settings.threads)
    return _PLANNERS[key]


def run_episode(
    policy: str,
    threshold: float,
    scene: str,
    seed: int,
    settings: LoopSettings,
    config: VADv2Config,
    recorder: list | None = None,
    labeller=None,
) -> Episode:
    """One episode. With `recorder`, each planning step's rendered frame and plan are appended.
    With `labeller`, it is called at every planning step before the car moves, as
    labeller(env, frames, oracle) with the frames so far and the oracle's `expert_plan` from the
    current state (the DAgger collector records visited states this way)."""
    from vadv2.models.data import highway as hw

    if settings.plan_hz not in PLAN_RATES:
        raise ValueError(f"plan_hz {settings.plan_hz}: the loop plans at one of {PLAN_RATES} Hz")
    if labeller is not None and settings.plan_hz != hw.POLICY_FREQUENCY:
        # Recorded samples index consecutive frames as the sensor's history (0.5 s apart).
        raise ValueError(f"recovery data is collected at the data's {hw.POLICY_FREQUENCY} Hz")
    stride = settings.plan_hz // hw.POLICY_FREQUENCY  # loop steps between the sensor's frames
    env = hw.make_env(
        scene,
        config,
        settings.duration,
        settings.env_config,
        "rgb_array" if recorder is not None else None,
        settings.plan_hz,
    )
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    ego = hw.install_expert(env, rng, cls=loop_ego_class())
    base = env.unwrapped
    base.observation_type.observe()  # re-render with the new ego as observer, as vadv2-data does
    planner = None if policy in ("expert", "oracle", "dart") else get_planner(policy, settings)
    perturb = Perturber(np.random.default_rng([seed, 1])) if policy == "dart" else None
    frames, latency, signals = [], [], []
    steps = fallbacks = 0
    done = False
    while not done:
        base.enable_auto_render = False
        frames.append(hw.frames_to_sensor(base.observation_type.obs)[-1].copy())
        plan, latency_ms = None, 0.0
        # Scoring starts at the same simulated time at every rate: once the sensor's history is full.
        ego.scoring = len(frames) >= (config.image_history - 1) * stride + 1
        if ego.scoring and (labeller is not None or policy in ("oracle", "dart")):
            start = time.perf_counter()
            oracle = hw.expert_plan(env, config.num_waypoints, config.dt)
            latency_ms = (time.perf_counter() - start) * 1000.0
            if labeller is not None:
                labeller(env, frames, oracle)
            if policy != "expert" and planner is None:
                trajectory = oracle[0] if perturb is None else perturb(oracle[0])
                plan = local_plan(trajectory[None], np.ones(1, np.float32), policy, config.dt)
        if planner is not None and ego.scoring:
            start = time.perf_counter()
            switching = policy == "vadv2-switch"
            # Only vadv2-switch falls back: the others drive top-1 whatever the confidence says.
            # The baseline is refined as VADv2 is; it has no conflict head and no consistency term.
            # The tolerance is always sent: 0 turns off a model's own post-solver.
            options = {
                "refine_tolerance": settings.refine,
                **(
                    {}
                    if policy == "deterministic"
                    else {
                        "conflict_threshold": settings.conflict_threshold if switching else 1.0,
                        **_consistency(ego, settings.consistency),
                    }
                ),
            }
            plan = planner.plan(
                sensor_stack(frames, config.image_history, stride),
                hw.ego_state(ego),
                0,  # 0: follow_lane
                threshold if switching else 0.0,
                policy == "vadv2-filter",
                **options,
            )
            latency_ms = (time.perf_counter() - start) * 1000.0
            c = plan.confidence
            signals.append([round(ego.clock, 2), c.top1, c.margin, c.normalized_entropy, c.conflict])
        if plan is not None:
            steps += 1
            fallbacks += not plan.use_learned
            latency.append(latency_ms)
            trajectory = plan.learned_trajectory()  # the post-solver's where it was asked for
            ego.follow(
                None
                if trajectory is None
                else plan_to_world(trajectory, ego.position, ego.heading, config.dt)
            )
        if recorder is not None:
            recorder.append(snapshot_frame(env, ego, plan, latency_ms, config.dt))
        _, _, terminated, truncated, _ = env.step(None)
        # merge-v0 has no step cap and ignores `duration`: the loop enforces it for every env.
        done = terminated or truncated or ego.crashed or ego.clock >= settings.duration - 1e-6
    partner = _crash_partner(env, ego) if ego.crashed else None
    env.close()
    jerk, lat_mean, lat_p95, comfortable = comfort(ego.trace)
    return Episode(
        policy=policy,
        threshold=threshold,
        scene=scene,
        seed=seed,
        crashed=bool(ego.crashed),
        crash_time_s=round(ego.clock, 2) if ego.crashed else None,
        crash_partner_xy=partner,
        offroad_s=round(ego.offroad_s, 2),
        offroad_events=ego.offroad_events,
        progress_m=round(ego.progress, 2),
        duration_s=round(ego.clock, 2),
        planning_steps=steps,
        fallback_steps=int(fallbacks),
        mean_abs_jerk=jerk,
        mean_abs_lat_accel=lat_mean,
        p95_abs_lat_accel=lat_p95,
        comfort=comfortable,
        plan_hz=settings.plan_hz,
        latency_ms=[round(x, 2) for x in latency],
        signals=[[None if x is None else round(float(x), 4) for x in row] for row in signals],
        offroad_starts_s=ego.offroad_starts,
    )


def sensor_stack(frames: list[np.ndarray], history: int, stride: int) -> np.ndarray:
    """The sensor's (history, H, W) stack from the loop's frames, one per loop step: every
    `stride`-th frame back from the newest, oldest first (0.5 s apart at any planning rate)."""
    return np.stack(frames[-1 - (history - 1) * stride :: stride])


def _consistency(ego, weight: float) -> dict:
    """The plan the ego is following, as the rest of it lies ahead in the current ego frame
    ((M, 3) rows of t s from now, x, y), with the weight to hold to it; nothing while the
    rule-based planner drives or with no weight."""
    from vadv2.models.data.highway import to_ego

    if weight <= 0 or ego.plan is None:
        return {}
    elapsed = ego.clock - ego.plan_start
    ahead = ego.plan[ego.plan[:, 0] > elapsed + 1e-6]  # (M, 3) world rows (t, x, y) still to come
    if not len(ahead):
        return {}
    xy = to_ego(ahead[:, 1:], np.asarray(ego.position, np.float64), float(ego.heading))
    return {
        "previous_plan": np.column_stack([ahead[:, 0] - elapsed, xy]).astype(np.float32),
        "consistency_weight": weight,
    }


def _crash_partner(env, ego) -> list[float] | None:
    """Ego-frame position of the nearest other crashed vehicle: in front means we ran into it
    (speed control), beside means a lane change cut it off, behind means it ran into us."""
    from vadv2.models.data.highway import to_ego

    others = [v for v in env.unwrapped.road.vehicles if v is not ego and v.crashed]
    if not others:
        return None
    near = min(others, key=lambda v: float(np.hypot(*(v.position - ego.position))))
    return [
        round(float(c), 2)
        for c in to_ego(np.asarray(near.position), np.asarray(ego.position), float(ego.heading))
    ]


def episode_job(args: tuple) -> dict:
    policy, threshold, scene, seed, settings, config_dict = args
    return asdict(run_episode(policy, threshold, scene, seed, settings, VADv2Config.from_dict(config_dict)))
