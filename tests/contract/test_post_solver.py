import numpy as np
import pytest

from vadv2.contract.post_solver import refine

DT = 0.5
T6 = np.arange(1, 7) * DT  # (6,) waypoint times


def plan(speed: float, accel: float = 0.0, lateral: float = 0.0) -> np.ndarray:
    """(6, 2) waypoints: constant acceleration along x, a lateral shift reached smoothly at 3 s."""
    x = speed * T6 + 0.5 * accel * T6**2
    y = lateral * (1 - np.cos(np.pi * T6 / T6[-1])) / 2
    return np.stack([x, y], -1).astype(np.float32)


def jerk_cost(x: np.ndarray, v0: float, a0: float, dt: float = DT) -> float:
    """Sum of squared third differences of (history from the state, 0, waypoints...): how hard
    the motion changes its acceleration, including at the hand-over from the current motion."""
    history = [-2 * v0 * dt + 2 * a0 * dt * dt, -v0 * dt + a0 * dt * dt / 2, 0.0]
    seq = np.concatenate([history, x])
    return float((np.diff(seq, 3) ** 2).sum())


def test_a_plan_that_continues_the_current_motion_comes_back_as_it_is():
    entry = plan(20.0)
    np.testing.assert_allclose(refine(entry, DT, np.array([20.0, 0.0]), np.zeros(2), 1.0), entry, atol=2e-3)
    # Beyond the horizon the solver holds the last segment's speed: a constant acceleration is kept
    # to within centimetres over the first seconds, eased off towards the end.
    entry = plan(15.0, 1.0)
    out = refine(entry, DT, np.array([15.0, 0.0]), np.array([1.0, 0.0]), 1.0)
    np.testing.assert_allclose(out[:4], entry[:4], atol=0.03)
    assert np.abs(out - entry).max() < 0.2


def test_a_speed_change_is_eased_in_from_the_current_speed_and_acceleration():
    entry = plan(24.0)  # asks for 24 m/s at once; the car drives 20 m/s, not accelerating
    out = refine(entry, DT, np.array([20.0, 0.0]), np.zeros(2), 1.0)
    first_speed = out[0, 0] / DT
    assert 20.0 < first_speed < 24.0 - 1.0  # continues from 20 m/s instead of jumping to 24
    assert jerk_cost(out[:, 0], 20.0, 0.0) < 0.2 * jerk_cost(entry[:, 0], 20.0, 0.0)
    assert np.abs(out - entry).max() < 3.5 and abs(out[-1, 0] - entry[-1, 0]) < 1.5  # and follows it
    # A tighter tolerance follows the entry more closely and smooths less.
    tight = refine(entry, DT, np.array([20.0, 0.0]), np.zeros(2), 0.05)
    assert np.abs(tight - entry).max() < np.abs(out - entry).max()
    assert jerk_cost(tight[:, 0], 20.0, 0.0) > jerk_cost(out[:, 0], 20.0, 0.0)


def test_a_brake_is_eased_in_within_the_tolerance():
    # The car drives the entry's 20 m/s and is not braking yet; the entry brakes at once.
    for decel in (1.0, 2.0, 4.0):
        entry = plan(20.0, -decel)
        out = refine(entry, DT, np.array([20.0, 0.0]), np.zeros(2), 1.0)
        # The speed over the first 0.5 s changes less from the car's 20 m/s than the entry's does,
        assert abs(out[0, 0] / DT - 20.0) < 0.6 * abs(entry[0, 0] / DT - 20.0)
        # and the brake is late by about the tolerance at most, even at 4 m/s^2.
        assert 0.0 < (out[:, 0] - entry[:, 0]).max() < 0.35 * decel
        assert out[-1, 0] < entry[-1, 0] + 1.0


def test_any_plan_gives_finite_waypoints_at_its_times():
    rng = np.random.default_rng(0)
    for _ in range(200):
        v0, a0 = rng.uniform(0, 35), rng.uniform(-5, 3)
        entry = plan(rng.uniform(0, 35), rng.uniform(-4, 2), rng.uniform(-4, 4))
        out = refine(entry, DT, np.array([v0, 0.0]), np.array([a0, rng.uniform(-1, 1)]), rng.uniform(0.1, 3))
        assert out.shape == (6, 2) and out.dtype == np.float32 and np.isfinite(out).all()
    for bad in (0.0, -1.0, np.inf):
        with pytest.raises(ValueError, match="tolerance"):
            refine(plan(20.0), DT, np.array([20.0, 0.0]), np.zeros(2), bad)


def test_lateral_moves_are_smoothed_both_ways():
    entry = plan(20.0, lateral=3.5)  # a lane change to the left within 3 s
    for sign in (1.0, -1.0):
        mirrored = entry * np.array([1.0, sign], np.float32)
        out = refine(mirrored, DT, np.array([20.0, 0.0]), np.zeros(2), 1.0)
        assert out[-1, 1] == pytest.approx(3.5 * sign, abs=0.5)  # still changes lane
        assert jerk_cost(out[:, 1], 0.0, 0.0) < jerk_cost(mirrored[:, 1], 0.0, 0.0)


def test_waypoints_at_steps_off_the_grid():
    entry = plan(10.0)[:, :] * np.array([0.5, 1.0], np.float32)  # 10 m/s at 0.25 s steps
    out = refine(entry, 0.25, np.array([10.0, 0.0]), np.zeros(2), 1.0)
    np.testing.assert_allclose(out, entry, atol=2e-3)
