"""Recovery data (DAgger and DART): states the learner visits, labelled by the expert from there.

Demonstrations only hold states on the expert's own path, so a planner that drifts slightly
off-centre or off-heading has never seen the way back. Here a driver other than the expert moves
the car through the closed loop (`closed_loop.episode.run_episode`):

    vadv2   the current learned planner's top-1, refined by its export's post-solver as served
            (DAgger: its own mistakes are what it must learn)
    dart    the oracle with perturbations (DART: cheaper, no model in the loop)

and every state it visits is labelled with the oracle's plan from that state
(`highway.expert_plan`: the IDM + MOBIL expert re-planned from the current road). The agents'
futures, conflict labels and map targets come from the same simulator rollout, so a recovery
sample has every field a demonstration has and both sit in the same shards.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vadv2.contract.config import VADv2Config
from vadv2.models.data.generate import SAMPLE_KEYS

from .closed_loop.episode import LoopSettings, PlannerSource, run_episode


def collect_episode(
    driver: str, scene: str, seed: int, settings: LoopSettings, config: VADv2Config
) -> dict | None:
    """One episode driven by `driver` -> sample arrays in vadv2-data's shard layout (plus the
    episode's frames), or None when no state could be labelled."""
    from vadv2.models.data import highway as hw

    samples: dict[str, list] = {k: [] for k in SAMPLE_KEYS}
    episode_frames: list[np.ndarray] = []

    def label(env, frames: list[np.ndarray], oracle) -> None:
        nonlocal episode_frames
        episode_frames = frames  # the loop's own list: it holds every frame when the episode ends
        trajectory, futures, crashed = oracle
        if crashed:  # no safe expert plan from here: nothing to learn from this state
            return
        ego = env.unwrapped.vehicle
        now = hw.snapshot_vehicles(env)
        others = [a for a in hw.nearby_agents(env) if a != id(ego)]
        samples["frame_index"].append(len(frames) - 1)
        samples["ego_state"].append(hw.ego_state(ego))
        samples["navi"].append(0)  # follow_lane, as in the demonstrations
        samples["trajectory"].append(trajectory)
        for key, value in hw.agent_arrays(now[id(ego)], others, now, futures).items():
            samples[key].append(value)
        polylines, classes, valid = hw.map_polylines(env, config.map_points)
        samples["map_points"].append(polylines)
        samples["map_classes"].append(classes)
        samples["map_valid"].append(valid)

    run_episode(driver, 0.0, scene, seed, settings, config, labeller=label)
    if not samples["frame_index"]:
        return None
    out = {k: np.stack(v) for k, v in samples.items()}
    out["frames"] = np.stack(episode_frames)  # (steps, H, W) uint8
    return out


def collect_for_data(
    driver: str,
    planner_dir: str | None,
    refine_tolerance: float,
    scene: str,
    seed: int,
    config: VADv2Config,
    duration: float,
) -> dict | None:
    """`collect_episode` in the shape `vadv2-data`'s workers call (one planner thread each); the
    planner drives its post-solver's plan at `refine_tolerance` (0: its top-1 as ranked)."""
    return collect_episode(
        driver,
        scene,
        seed,
        LoopSettings(
            duration,
            {},
            PlannerSource(model_dir=Path(planner_dir)) if planner_dir else None,
            None,
            1,
            refine=refine_tolerance,
        ),
        config,
    )
