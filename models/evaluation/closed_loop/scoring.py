"""Closed-loop metrics (CARLA's leaderboard in spirit), intervals, the threshold choice, targets."""

from __future__ import annotations

import math

import numpy as np

COLLISION_PENALTY = 0.60
OFFROAD_PENALTY = 0.65  # per excursion off the road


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


# Safety first, within a budget: a threshold that lets the learned planner drive more often but
# collide more is not a better operating point (the val study of the shipped model: 0.05 hands
# over 8 % of steps and collides in 9.5 % of episodes, 0.1 hands over 15 % and never collides).
MAX_FALLBACK = 0.20


def recommend_threshold(study: list[dict], max_fallback: float = MAX_FALLBACK) -> float | None:
    """The threshold with the fewest collisions among those handing at most `max_fallback` of the
    steps to the rule-based planner; ties go to the least fallback (the driving score would prefer
    more of it, since the fallback is the demonstrator: round 3's val study tied 0.15 and 0.2 at no
    collision and DS 0.997, and a DS tie-break took 0.2 by < 0.001 at 14.9 % fallback against
    10.4 %). Run it on the val split: choosing on test seeds would tune on them."""
    allowed = [r for r in study if r["fallback_rate"] <= max_fallback]
    if not allowed:
        return None
    return min(allowed, key=lambda r: (r["collision_rate"], r["fallback_rate"]))["threshold"]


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
