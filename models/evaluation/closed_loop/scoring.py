"""Closed-loop metrics (CARLA's leaderboard in spirit), intervals, the threshold choice, targets."""

from __future__ import annotations

import math

import numpy as np

COLLISION_PENALTY = 0.60
OFFROAD_PENALTY = 0.65  # per excursion off the road
# nuPlan's comfort bounds (its ego_is_comfortable metric, which NAVSIM's PDM score reuses):
# (signal, lower, upper) in m/s^2, m/s^3, rad/s, rad/s^2.
COMFORT_BOUNDS = (
    ("lon_accel", -4.05, 2.40),
    ("lat_accel", -4.89, 4.89),
    ("yaw_rate", -0.95, 0.95),
    ("yaw_accel", -1.93, 1.93),
    ("lon_jerk", -4.13, 4.13),
    ("jerk", 0.0, 8.37),
)
# Savitzky-Golay windows in 0.1 s samples, as NAVSIM's comfort metrics filter nuPlan's signals:
# 8 for acceleration, 15 for jerk and the yaw rate and acceleration.
ACCEL_WINDOW, JERK_WINDOW = 8, 15
WARNING_HORIZON_S = 3.0  # a planning step is "before an incident" when one follows within this


def wilson(successes: int, n: int, z: float = 1.96) -> list[float]:
    """95 % Wilson score interval of a rate: sound at 0 and 1 too, where the normal one collapses."""
    if n == 0:
        return [0.0, 1.0]
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [round(max(centre - half, 0.0), 4), round(min(centre + half, 1.0), 4)]


def comfort_score(t: np.ndarray, speed: np.ndarray, heading: np.ndarray) -> float:
    """Share of the trace's samples (t, speed, heading: (S,) each) inside every COMFORT_BOUNDS
    bound. Derivatives are Savitzky-Golay filtered with NAVSIM's windows: differenced 0.1 s
    samples turn one step of highway-env's heading snap into a spike no passenger would feel.
    (nuPlan scores a whole run pass/fail; the share says how far from passing it is.)"""
    from scipy.signal import savgol_filter

    if len(t) < JERK_WINDOW:
        return 1.0
    dt = float(np.median(np.diff(t)))

    def rate(x: np.ndarray, window: int) -> np.ndarray:
        return savgol_filter(x, window, 2, deriv=1, delta=dt)

    yaw_rate = rate(np.unwrap(heading), JERK_WINDOW)
    lon_accel = rate(speed, ACCEL_WINDOW)
    lat_accel = speed * yaw_rate
    lon_jerk = rate(lon_accel, JERK_WINDOW)
    signals = {
        "lon_accel": lon_accel,
        "lat_accel": lat_accel,
        "yaw_rate": yaw_rate,
        "yaw_accel": rate(yaw_rate, JERK_WINDOW),
        "lon_jerk": lon_jerk,
        "jerk": np.hypot(lon_jerk, rate(lat_accel, JERK_WINDOW)),
    }
    inside = np.ones(len(t), bool)
    for name, low, high in COMFORT_BOUNDS:
        inside &= (signals[name] >= low) & (signals[name] <= high)
    return float(inside.mean())


def auroc(scores: np.ndarray, positive: np.ndarray) -> float | None:
    """Area under the ROC curve of `scores` (higher: more alarming) for the boolean `positive`,
    ties counted half (the Mann-Whitney U statistic); None without both classes."""
    from scipy.stats import rankdata

    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return None
    ranks = rankdata(scores)
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


# Each signal as an alarm, higher meaning "hand over": low top-1 probability, low margin between
# the first two plans, high normalised entropy, high mass on plans that conflict with the model's
# own predicted scene.
SIGNALS = {
    "top1": lambda s: -s[:, 1],
    "margin": lambda s: -s[:, 2],
    "entropy": lambda s: s[:, 3],
    "conflict": lambda s: s[:, 4],
}
SIGNAL_COLUMNS = 5  # t, top1, margin, entropy, conflict (NaN where the planner had no perception)


def signal_quality(episodes: list[dict], threshold: float, horizon: float = WARNING_HORIZON_S) -> dict:
    """How well each confidence signal of the learned planner's answers warns of a collision or an
    excursion off the road within `horizon` seconds, over the planning steps of top-1-alone
    episodes: AUROC, and the fallback that switching would spend on episodes driven cleanly
    (at the served `threshold` for the top-1 probability; for every signal, at the alarm level
    that catches 80 % of the steps before an incident)."""
    steps, positive, clean = [], [], []
    for e in episodes:
        if not e["signals"]:  # it ended before the first plan: a crash during the warm-up, say
            continue
        rows = np.asarray(e["signals"], np.float64).reshape(len(e["signals"]), -1)  # (steps, [t, top1, ...])
        # Reports written before the conflict column have 4.
        rows = np.pad(rows, ((0, 0), (0, SIGNAL_COLUMNS - rows.shape[1])), constant_values=np.nan)
        incidents = np.array(([e["crash_time_s"]] if e["crashed"] else []) + e["offroad_starts_s"])
        t = rows[:, :1]
        before = (
            ((incidents[None, :] >= t) & (incidents[None, :] - t <= horizon)).any(1)
            if len(incidents)
            else np.zeros(len(rows), bool)
        )
        steps.append(rows)
        positive.append(before)
        clean.append(np.full(len(rows), not incidents.size))
    if not steps:
        return {}
    rows, positive, clean = np.concatenate(steps), np.concatenate(positive), np.concatenate(clean)
    out = {
        "horizon_s": horizon,
        "steps": len(rows),
        "steps_before_incident": int(positive.sum()),
        "clean_fallback_at_threshold": float((rows[clean, 1] < threshold).mean()) if clean.any() else None,
    }
    for name, alarm in SIGNALS.items():
        score = alarm(rows)
        if np.isnan(score).any():  # a signal some steps lack is not compared
            out[name] = {"auroc": None, "clean_fallback_at_80pct_recall": None}
            continue
        level = np.percentile(score[positive], 20) if positive.any() else None
        out[name] = {
            "auroc": auroc(score, positive),
            "clean_fallback_at_80pct_recall": (
                float((score[clean] >= level).mean()) if level is not None and clean.any() else None
            ),
        }
    return out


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
        "comfort": float(np.mean([e["comfort"] for e in episodes])),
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
    """The closed-loop targets, each checked where the policies it compares were run."""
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
