"""Plan-to-plan consistency: how far each trajectory lies from the plan being driven.

A plan chosen afresh from thousands of entries at every step, with nothing tying it to the last
one, weaves between near-equivalent trajectories. Ranking by p(a) * exp(-w * d(a)), with d the
distance to the previous plan at the times both cover, keeps the car on its plan unless the
model's preference for another outweighs the cost of changing. numpy only: the service applies it
to the planner's probabilities, the closed loop measures it.
"""

from __future__ import annotations

import numpy as np

MAX_PREVIOUS_POINTS = 64


def plan_distance(trajectories: np.ndarray, dt: float, previous: np.ndarray) -> np.ndarray:
    """(N, T, 2) trajectories with waypoints `dt` apart from now, and the previous plan's (M, 3)
    rows of (t s from now, x, y) in the current ego frame -> (N,) mean distance in metres between
    each trajectory and the previous plan at the previous plan's times within the horizon
    (trajectories start at the ego, t = 0). 0 for every trajectory when no time falls inside."""
    horizon = trajectories.shape[1] * dt
    rows = previous[(previous[:, 0] > 0) & (previous[:, 0] <= horizon + 1e-6)]  # (M', 3)
    if len(rows) == 0:
        return np.zeros(len(trajectories), np.float32)
    path = np.concatenate([np.zeros_like(trajectories[:, :1]), trajectories], axis=1)  # (N, T + 1, 2)
    u = rows[:, 0] / dt  # (M',) position in waypoint steps
    lo = np.minimum(np.floor(u).astype(int), trajectories.shape[1] - 1)
    frac = (u - lo)[None, :, None]  # (1, M', 1)
    at = path[:, lo] * (1 - frac) + path[:, lo + 1] * frac  # (N, M', 2) interpolated at the rows' times
    return np.linalg.norm(at - rows[None, :, 1:], axis=-1).mean(axis=1).astype(np.float32)


def consistent_ranking(probabilities: np.ndarray, distance: np.ndarray, weight: float) -> np.ndarray:
    """(N,) scores to rank by: p * exp(-weight * d), computed in log space so that a large weight
    or distance underflows no probability to an exact tie."""
    return np.log(np.maximum(probabilities, np.finfo(np.float32).tiny)) - weight * distance
