import numpy as np
import pytest

from vadv2.contract.consistency import consistent_ranking, plan_distance


def straight(speed: float, drift: float = 0.0) -> np.ndarray:
    """(6, 2) waypoints 0.5 s apart, drifting linearly to `drift` metres left at 3 s."""
    k = np.arange(1, 7)
    return np.stack([speed * 0.5 * k, drift * k / 6], -1).astype(np.float32)


def test_distance_is_measured_at_the_previous_plans_own_times():
    trajs = np.stack([straight(20.0), straight(20.0, drift=1.0), straight(10.0)])  # (3, 6, 2)
    # The plan being driven, 0.5 s on: 20 m/s straight ahead, its points at 0.25 s .. 2.75 s from now.
    t = np.arange(0.25, 3.0, 0.5)
    previous = np.column_stack([t, 20.0 * t, np.zeros_like(t)])
    d = plan_distance(trajs, 0.5, previous)
    assert d[0] == pytest.approx(0.0, abs=1e-5)  # interpolated between waypoints, from the ego at t = 0
    assert d[1] == pytest.approx(np.mean(np.hypot(0.0, t / 3.0)), rel=1e-5)  # drifts 1 m left over 3 s
    assert d[2] == pytest.approx(np.mean(10.0 * t), rel=1e-5)
    # Times beyond the horizon, or none at all, weigh nothing.
    assert plan_distance(trajs, 0.5, np.array([[3.5, 70.0, 0.0]])).tolist() == [0.0, 0.0, 0.0]


def test_the_consistency_weight_trades_probability_for_staying_on_plan():
    p = np.array([0.5, 0.4, 1e-45], np.float32)
    d = np.array([2.0, 0.0, 0.0], np.float32)
    assert np.argmax(consistent_ranking(p, d, 0.0)) == 0
    assert np.argmax(consistent_ranking(p, d, 0.5)) == 1  # 0.5 e^-1 < 0.4
    # A probability that underflows still ranks below one that does not.
    assert consistent_ranking(p, d, 50.0)[2] < consistent_ranking(p, d, 50.0)[1]
