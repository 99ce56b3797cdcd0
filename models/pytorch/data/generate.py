"""`vadv2-data`: expert demonstrations from highway-env, written as sharded .npz files.

Each episode: a scene family, a seed, the ego driven by IDM + MOBIL, one sample per 0.5 s step.
A sample holds the sensor frame, ego state, navigation command, the expert's future T x 2
trajectory in the ego frame, nearby agents with their futures, and lane polylines. Episodes in
which the expert crashes are dropped (and counted). Splits are by episode seed: seed ranges never
overlap, and the test range is never used for tuning.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import shlex
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vadv2.contract.arguments import integer_at_least, positive_number
from vadv2.contract.config import VADv2Config

log = logging.getLogger(__name__)

SPLIT_SEED_BASE = {"train": 0, "val": 1_000_000, "test": 2_000_000}
SPLIT_SPAN = 1_000_000  # seeds per split
SHARD_EPISODES = 10
# One episode -> its sample arrays (None: nothing usable). Module-level functions (or partials of
# them), so worker processes can unpickle them.
Collect = Callable[[str, int, "VADv2Config", float], "dict | None"]


@dataclass(frozen=True)
class Driving:
    """Who drives the episodes, as the manifest records it: what collects one episode, the exported
    planner in the loop (None: no learned planner drives) and the post-solver tolerance it drives
    with (m; 0: its plans as ranked)."""

    collect: Collect
    planner_dir: str | None = None
    refine_tolerance: float = 0.0


Driver = Callable[[argparse.Namespace], Driving]


def split_seeds(split: str, episodes: int, offset: int = 0) -> list[int]:
    if offset < 0 or offset + episodes > SPLIT_SPAN:
        raise ValueError(f"seeds {offset}..{offset + episodes} leave the split's range of {SPLIT_SPAN}")
    return [SPLIT_SEED_BASE[split] + offset + i for i in range(episodes)]


def run_episode(scene: str, seed: int, config: VADv2Config, duration: float) -> dict | None:
    """One expert episode -> arrays of its usable samples, or None when the expert crashed."""
    from . import highway as hw  # imported here so worker processes set up SDL themselves

    env = hw.make_env(scene, config, duration)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    ego = hw.install_expert(env, rng)
    base = env.unwrapped
    base.observation_type.observe()  # re-render with the expert as observer (same pose)
    frames, states, snaps, agents, maps = [], [], [], [], []
    done = False
    while not done:
        base.enable_auto_render = False
        frames.append(hw.frames_to_sensor(base.observation_type.obs)[-1].copy())
        states.append(hw.ego_state(ego))
        snaps.append(hw.snapshot_vehicles(env))
        agents.append(hw.nearby_agents(env))
        maps.append(hw.map_polylines(env, config.map_points))
        _, _, terminated, truncated, info = env.step(None)
        # merge-v0 has no step cap and ignores `duration`: cap every env here, as the loop does.
        done = terminated or truncated or len(frames) >= round(duration * hw.POLICY_FREQUENCY)
        if ego.crashed:
            env.close()
            return None
    env.close()
    t, h = config.num_waypoints, config.image_history
    ego_id = id(ego)
    samples: dict[str, list] = {k: [] for k in SAMPLE_KEYS}
    for s in range(h - 1, len(frames) - t):
        if any(ego_id not in snaps[s + k] for k in range(t + 1)):
            continue
        pose = snaps[s][ego_id]
        fut_world = np.stack([snaps[s + k][ego_id].position for k in range(1, t + 1)])
        samples["frame_index"].append(s)
        samples["ego_state"].append(states[s])
        samples["navi"].append(0)  # follow_lane: highway and merge routes have no turns
        samples["trajectory"].append(hw.to_ego(fut_world, pose.position, pose.heading).astype(np.float32))
        others = [a for a in agents[s] if a != ego_id]
        for key, value in hw.agent_arrays(pose, others, snaps[s], snaps[s + 1 : s + t + 1]).items():
            samples[key].append(value)
        polylines, classes, valid = maps[s]
        samples["map_points"].append(polylines)
        samples["map_classes"].append(classes)
        samples["map_valid"].append(valid)
    if not samples["frame_index"]:
        return None
    out = {k: np.stack(v) for k, v in samples.items()}
    out["frames"] = np.stack(frames)  # (steps, H, W) uint8
    return out


SAMPLE_KEYS = (
    "frame_index", "ego_state", "navi", "trajectory", "agent_boxes", "agent_velocity", "agent_future",
    "agent_future_valid", "agent_valid", "map_points", "map_classes", "map_valid",
)


def write_shard(path: Path, episodes: list[tuple[str, int, dict]]) -> int:
    """Concatenate episodes into one shard; frame_index is rebased onto the shard's frame array."""
    arrays: dict[str, list] = {k: [] for k in (*SAMPLE_KEYS, "frames", "episode_seed", "scene")}
    offset = 0
    for scene, seed, ep in episodes:
        n = len(ep["frame_index"])
        for k in SAMPLE_KEYS:
            arrays[k].append(ep[k] + offset if k == "frame_index" else ep[k])
        arrays["frames"].append(ep["frames"])
        arrays["episode_seed"].append(np.full(n, seed, np.int64))
        arrays["scene"].append(np.full(n, scene))
        offset += len(ep["frames"])
    np.savez_compressed(path, **{k: np.concatenate(v) for k, v in arrays.items()})
    return sum(len(ep["frame_index"]) for _, _, ep in episodes)


def _shard_job(path: str, jobs: list[tuple[str, int]], config_dict: dict, duration: float, collect: Collect) -> dict:
    config = VADv2Config.from_dict(config_dict)
    kept, crashed = [], []
    for scene, seed in jobs:
        ep = collect(scene, seed, config, duration)
        if ep is None:
            crashed.append([scene, seed])
        else:
            kept.append((scene, seed, ep))
    samples = write_shard(Path(path), kept) if kept else 0
    if not kept:
        Path(path).unlink(missing_ok=True)
    digest = file_sha256(Path(path)) if kept else None
    return {"path": Path(path).name if kept else None, "samples": samples, "episodes": len(kept), "dropped": crashed, "sha256": digest}


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def source_commit(path: Path) -> str | None:
    """The git commit `path` is checked out at ("+dirty" with uncommitted changes), so a manifest
    names the code that made its shards; None outside a git checkout (an installed wheel)."""
    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(path), *args], capture_output=True, text=True, check=True).stdout.strip()

    try:
        # An untracked folder inside a checkout (a planner exported into runs/) is not that commit's.
        git("ls-files", "--error-unmatch", ".")
        head = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.CalledProcessError):
        return None
    return head + ("+dirty" if dirty else "")


def expert_driver(args: argparse.Namespace) -> Driving:
    return Driving(run_episode)


def main(argv: list[str] | None = None, drivers: Mapping[str, Driver] | None = None) -> int:
    """`drivers` maps --driver choices to their `Driving`: what collects one episode, and how any
    learned planner in the loop drives (recorded in the manifest). This package knows the expert;
    the recovery drivers need a planner in the loop and are added by `vadv2.evaluation.data`,
    which sits above."""
    drivers = drivers or {"expert": expert_driver}
    parser = argparse.ArgumentParser(
        prog="vadv2-data",
        description="Generate expert driving demonstrations from highway-env into sharded .npz files plus a manifest.",
    )
    parser.add_argument("--out", default="data/demos", help="output folder (default data/demos)")
    parser.add_argument("--train-episodes", type=integer_at_least(0), default=800, help="training episodes (default 800)")
    parser.add_argument("--val-episodes", type=integer_at_least(0), default=60, help="validation episodes (default 60)")
    parser.add_argument("--test-episodes", type=integer_at_least(0), default=60, help="test episodes (default 60)")
    parser.add_argument(
        "--scenes",
        default=",".join(_default_scenes()),
        help="comma-separated scene families (default: the seven of the shipped data; dense-2lane .. dense-5lane "
        "add denser traffic on 2-5 lanes)",
    )
    parser.add_argument("--duration", type=positive_number, default=30.0, help="episode length in seconds (default 30)")
    parser.add_argument("--workers", type=integer_at_least(1), default=2, help="worker processes (default 2: both cores)")
    parser.add_argument("--tiny", action="store_true", help="use the tiny test model's sensor size")
    parser.add_argument(
        "--driver", default="expert", choices=tuple(drivers),
        help="who drives: the expert (demonstrations, labelled by what it then drove), or recovery data labelled "
        "by the oracle from every visited state: vadv2 (DAgger: the learned planner of --planner-dir drives) or "
        "dart (the oracle with perturbations) (default expert)",
    )
    parser.add_argument("--planner-dir", help="exported model directory that drives with --driver vadv2 (default: the shipped one)")
    parser.add_argument(
        "--seed-offset", type=integer_at_least(0), default=0,
        help="added to every split's seeds, so recovery rounds visit episodes of their own (default 0)",
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    from vadv2.contract.config import tiny_config
    from .highway import FAMILIES

    scenes = args.scenes.split(",")
    unknown = [s for s in scenes if s not in FAMILIES]
    if unknown:
        print(f"vadv2-data: error: unknown scenes {unknown}; choose from {sorted(FAMILIES)}", file=sys.stderr)  # noqa: T201
        return 2
    config = tiny_config() if args.tiny else VADv2Config()
    driving = drivers[args.driver](args)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"vadv2-data: error: --out {out} is a file, not a folder", file=sys.stderr)  # noqa: T201
        return 2
    counts = {"train": args.train_episodes, "val": args.val_episodes, "test": args.test_episodes}
    jobs = []
    try:
        for split, n in counts.items():
            # Scene families take turns, so every split holds every family.
            episodes = [(scenes[i % len(scenes)], seed) for i, seed in enumerate(split_seeds(split, n, args.seed_offset))]
            for k in range(0, len(episodes), SHARD_EPISODES):
                jobs.append((split, str(out / f"{split}-{k // SHARD_EPISODES:05d}.npz"), episodes[k : k + SHARD_EPISODES]))
    except ValueError as exc:  # --seed-offset past the split's seeds: before any folder is made
        print(f"vadv2-data: error: --seed-offset: {exc}", file=sys.stderr)  # noqa: T201
        return 2
    sensor = {k: config.to_dict()[k] for k in ("image_history", "image_height", "image_width", "image_scale", "num_waypoints", "dt", "map_points")}
    manifest_path = out / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {"shards": {}}
    asked = {
        "config": sensor, "scenes": scenes, "driver": args.driver, "seed_offset": args.seed_offset,
        "duration_s": args.duration, "planner_dir": driving.planner_dir, "split_seed_base": SPLIT_SEED_BASE,
        "refine_tolerance": driving.refine_tolerance,
    }  # fmt: skip
    # Data made before the manifest named a tolerance was driven as ranked.
    made = {k: manifest.get(k, 0.0 if k == "refine_tolerance" else None) for k in asked}
    if manifest["shards"] and made != asked:
        # Resuming keeps the shards already made: with other settings the folder would mix two
        # data sets under one manifest (tiny shards listed as full-size ones).
        differ = sorted(k for k in asked if made[k] != asked[k])
        print(f"vadv2-data: error: --out {out} holds data made with other {differ}; resume with the same flags or use another --out", file=sys.stderr)  # noqa: T201
        return 2
    out.mkdir(parents=True, exist_ok=True)
    # Written before the first shard, so a run stopped half-way names its settings and resumes with
    # the same flags; each shard also keeps the commit of the run that made it.
    manifest.update(
        {
            "command": shlex.join(["vadv2-data", *(sys.argv[1:] if argv is None else argv)]),
            "commit": source_commit(Path(__file__).parent),
            "planner_commit": source_commit(Path(driving.planner_dir)) if driving.planner_dir else None,
            "episodes": counts,
            **asked,
        }
    )
    manifest_path.write_text(json.dumps(manifest, indent=1))
    todo = [j for j in jobs if Path(j[1]).name not in manifest["shards"]]  # resumable: done shards are kept
    log.info("%d shards (%d already done), %d workers", len(jobs), len(jobs) - len(todo), args.workers)
    start = time.time()
    with ProcessPoolExecutor(args.workers) as pool:
        futures = {pool.submit(_shard_job, path, eps, config.to_dict(), args.duration, driving.collect): (split, path) for split, path, eps in todo}
        for done, fut in enumerate(as_completed(futures), 1):
            split, path = futures[fut]
            result = fut.result()
            manifest["shards"][Path(path).name] = {"split": split, **result, "commit": manifest["commit"]}
            manifest_path.write_text(json.dumps(manifest, indent=1))
            rate = sum(s["samples"] for s in manifest["shards"].values()) / max(time.time() - start, 1e-6)
            log.info("[%d/%d] %s: %d samples, %d dropped (%.0f samples/s overall)", done, len(todo), Path(path).name,
                     result["samples"], len(result["dropped"]), rate)
    totals = {s: sum(v["samples"] for v in manifest["shards"].values() if v["split"] == s) for s in counts}
    log.info("done in %.0f s: samples %s -> %s", time.time() - start, totals, manifest_path)
    return 0


def _default_scenes() -> list[str]:
    from .highway import SCENES

    return list(SCENES)


if __name__ == "__main__":
    raise SystemExit(main())
