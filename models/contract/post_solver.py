"""The optimisation-based post-solver the paper pairs with the ranked proposals: the chosen
vocabulary trajectory, refined into the smoothest motion that starts from the ego's own speed and
acceleration and stays close to it.

A vocabulary entry starts at the ego but knows nothing of how the car is moving now: re-planned
every 0.5 s, the speed it asks for jumps at every re-plan, and the controller's acceleration with
it. The refinement minimises the integral of squared jerk on a 0.1 s grid plus the squared
distance to the entry's waypoints, with the current velocity and acceleration as the grid's
history, so that a new plan continues the motion the last one left. The problem is a fixed
quadratic, so its solution is linear in (waypoints, velocity, acceleration): one small matrix per
(T, dt, tolerance), built once. numpy only: the service applies it to the top-1.
"""

from __future__ import annotations

import functools

import numpy as np

GRID_S = 0.1  # the solver's time step (at most): the simulator's, and a car controller's
# The ego_state fields the refinement starts from: the motion now, in the ego frame.
STATE_FIELDS = ("speed", "accel_x", "accel_y")
JERK_SCALE = 1.0  # m/s^3: the jerk that costs as much as `tolerance` metres of distance to the entry
# The tolerances a request or a manifest may name: below 1 cm the refined plan is the entry (and
# the weight 1/tol^2 overflows for the smallest floats); beyond 10 m it no longer follows the entry.
MIN_TOLERANCE_M, MAX_TOLERANCE_M = 0.01, 10.0


def tolerance_problem(tolerance: float) -> str | None:
    """Why `tolerance` is not a setting of the post-solver (0: off); None where it is one."""
    if tolerance == 0 or MIN_TOLERANCE_M <= tolerance <= MAX_TOLERANCE_M:
        return None
    return f"must be 0 (no refinement) or between {MIN_TOLERANCE_M:g} and {MAX_TOLERANCE_M:g} m, got {tolerance:g}"


# Bounded: a client may send any tolerance, and each costs one solve.
@functools.lru_cache(maxsize=64)
def refinement_matrix(steps: int, dt: float, tolerance: float) -> np.ndarray:
    """(steps, steps + 2) M with refined = M @ [w_1..w_steps, v0, a0] for one axis: its waypoints
    `dt` apart from t = 0 (the ego, not included), its velocity and acceleration now. The least
    squares of the integral of squared jerk over the grid's positions q_1..q_n (q_0 = 0), plus the
    squared distance to each waypoint over `tolerance`^2, is linear in those inputs."""
    if not 0.0 < tolerance < np.inf:
        raise ValueError(f"tolerance must be a positive number of metres, got {tolerance}")
    per = max(round(dt / GRID_S), 1)  # grid steps per waypoint step
    n, h = steps * per, dt / per
    # Third differences j_k = (q_k - 3 q_{k-1} + 3 q_{k-2} - q_{k-3}) / h^3, k = 1..n, over the
    # extended sequence (q_-2, q_-1, q_0, q_1..q_n); the history is the Taylor expansion of the
    # current motion: q_-1 = -v0 h + a0 h^2 / 2, q_-2 = -2 v0 h + 2 a0 h^2.
    coeffs = np.array([-1.0, 3.0, -3.0, 1.0]) / h**3
    jerk_q = np.zeros((n, n))  # (n, n) jerk rows on the unknowns
    jerk_s = np.zeros((n, 2))  # (n, 2) jerk rows on (v0, a0)
    history = {-2: (-2 * h, 2 * h * h), -1: (-h, h * h / 2), 0: (0.0, 0.0)}
    for k in range(1, n + 1):
        for c, idx in zip(coeffs, range(k - 3, k + 1), strict=True):
            if idx >= 1:
                jerk_q[k - 1, idx - 1] += c
            else:
                jerk_s[k - 1] += c * np.array(history[idx])
    select = np.zeros((steps, n))  # (steps, n) the grid points at the waypoints' times
    select[np.arange(steps), np.arange(1, steps + 1) * per - 1] = 1.0
    jerk_w, track_w = h / JERK_SCALE**2, 1.0 / tolerance**2
    hessian = jerk_w * jerk_q.T @ jerk_q + track_w * select.T @ select  # (n, n)
    rhs = np.concatenate([track_w * select.T, -jerk_w * jerk_q.T @ jerk_s], axis=1)  # (n, steps + 2)
    return select @ np.linalg.solve(hessian, rhs)  # (steps, steps + 2)


def refine(
    trajectory: np.ndarray, dt: float, velocity: np.ndarray, accel: np.ndarray, tolerance: float
) -> np.ndarray:
    """(T, 2) ego-frame waypoints `dt` apart (x forward, y left), the ego's (2,) velocity and
    acceleration in the same frame -> (T, 2) refined waypoints at the same times. `tolerance` (m):
    the distance from a waypoint that costs as much as 1 m/s^3 of jerk held for a second."""
    w = np.asarray(trajectory, np.float64)
    # One more waypoint, the entry's last segment continued: without it nothing ties the end of
    # the horizon, and the least-jerk path overshoots the last waypoint (a lane change would end
    # beyond the lane's centre).
    w = np.concatenate([w, 2 * w[-1:] - w[-2:-1]])  # (T + 1, 2)
    m = refinement_matrix(len(w), float(dt), float(tolerance))  # (T + 1, T + 3)
    inputs = np.concatenate([w, np.stack([velocity, accel]).astype(np.float64)])  # (T + 3, 2)
    return (m @ inputs)[:-1].astype(np.float32)  # (T, 2)


def missing_state_fields(fields: tuple[str, ...]) -> str | None:
    """Why a model whose ego_state is laid out as `fields` cannot be refined; None where it can."""
    missing = [f for f in STATE_FIELDS if f not in fields]
    return (
        f"the post-solver starts from ego_state fields {list(STATE_FIELDS)}; this model has no {missing}"
        if missing
        else None
    )


def refine_from_state(
    trajectory: np.ndarray, dt: float, ego_state, fields: tuple[str, ...], tolerance: float
) -> np.ndarray:
    """`refine` from an ego_state vector laid out as `fields` (the feature spec's). The speed is
    along the ego's heading, so the velocity is (speed, 0)."""
    if reason := missing_state_fields(fields):
        raise ValueError(reason)
    speed, accel_x, accel_y = (float(ego_state[fields.index(f)]) for f in STATE_FIELDS)
    return refine(trajectory, dt, np.array([speed, 0.0]), np.array([accel_x, accel_y]), tolerance)
