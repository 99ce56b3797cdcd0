import numpy as np

from vadv2.contract.conflict import (
    MAP_AHEAD,
    cannot_stop_behind,
    closes_too_fast,
    collides,
    conflict_labels,
    off_road,
    perceived_conflicts,
)


def straight(speed: float, lateral_end: float = 0.0, t: int = 6) -> np.ndarray:
    """(T, 2) waypoints at 0.5 s, drifting linearly to `lateral_end` metres left."""
    k = np.arange(1, t + 1)
    return np.stack([speed * 0.5 * k, lateral_end * k / t], -1).astype(np.float32)


def test_collision_needs_the_same_place_at_the_same_time():
    trajs = np.stack([straight(20.0), straight(5.0), straight(20.0, lateral_end=8.0)])  # (3, T, 2)
    # One car 40 m ahead in our lane, standing still.
    boxes = np.array([[40.0, 0.0, 5.0, 2.0, 1.0, 0.0]], np.float32)
    future = np.zeros((1, 6, 2), np.float32)
    hit = collides(trajs, boxes, future, np.ones((1, 6), bool))
    assert hit.tolist() == [True, False, False]  # fast hits it; slow stops short; the lane change passes
    # The same car driving away at our speed is never reached.
    moving = np.cumsum(np.full((1, 6, 2), [10.0, 0.0], np.float32), axis=1)
    assert not collides(trajs, boxes, moving, np.ones((1, 6), bool)).any()


def moving(x: float, y: float, speed: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One agent at (x, y) driving at `speed` along x: boxes (1, 6), future (1, T, 2), valid (1, T)."""
    future = np.stack([speed * 0.5 * np.arange(1, 7), np.zeros(6)], -1)[None].astype(np.float32)
    return np.array([[x, y, 5.0, 2.0, 1.0, 0.0]], np.float32), future, np.ones((1, 6), bool)


def test_closing_on_the_car_ahead_too_fast_is_a_conflict_though_no_box_touches():
    slower_ahead = moving(45.0, 0.0, 10.0)
    fast, calm = straight(20.0), straight(12.0)
    trajs = np.stack([fast, calm])
    assert not collides(trajs, *slower_ahead).any()  # 10 m apart at 3 s, closing at 10 m/s
    assert closes_too_fast(trajs, *slower_ahead, dt=0.5).tolist() == [True, False]


def test_a_gap_in_the_next_lane_is_too_small_when_its_follower_closes_it():
    follower = moving(-20.0, 4.0, 24.0)  # in the left lane, 20 m behind, 4 m/s faster
    keep, change = straight(20.0), straight(20.0, lateral_end=4.0)
    trajs = np.stack([keep, change])
    assert not collides(trajs, *follower).any()
    assert closes_too_fast(trajs, *follower, dt=0.5).tolist() == [False, True]
    # The same follower in our own lane is its driver's to avoid, as in NAVSIM's TTC.
    behind = moving(-20.0, 0.0, 24.0)
    assert not closes_too_fast(keep[None], *behind, dt=0.5).any()


def test_ending_the_horizon_too_fast_for_the_gap_is_a_conflict_though_no_box_touches():
    fast, calm = straight(20.0), straight(12.0)
    trajs = np.stack([fast, calm])
    # 46 m ahead at 10 m/s: at 3 s the fast plan is 11 m behind it, closing at 10 m/s.
    slower_ahead = moving(46.0, 0.0, 10.0)
    assert not collides(trajs, *slower_ahead).any()
    assert not closes_too_fast(trajs, *slower_ahead, dt=0.5).any()  # 1 s at 10 m/s still leaves the gap
    # Braking at 4 m/s^2 needs 12.5 m to shed 10 m/s; at 12 m/s^2 the 11 m left are enough.
    assert cannot_stop_behind(trajs, *slower_ahead, dt=0.5, brake=4.0).tolist() == [True, False]
    assert not cannot_stop_behind(trajs, *slower_ahead, dt=0.5, brake=12.0).any()
    # The same car one lane over, or one the ego is not closing on, is no conflict.
    assert not cannot_stop_behind(trajs, *moving(46.0, 4.0, 10.0), dt=0.5, brake=4.0).any()
    assert not cannot_stop_behind(trajs, *moving(45.0, 0.0, 25.0), dt=0.5, brake=4.0).any()
    # A future whose last step is not recorded gives no velocity to judge by.
    boxes, future, valid = slower_ahead
    valid = valid.copy()
    valid[0, -1] = False
    assert not cannot_stop_behind(trajs, boxes, future, valid, dt=0.5, brake=4.0).any()


def test_conflict_labels_add_the_stopping_gap_only_when_asked():
    trajs = np.stack([straight(20.0), straight(12.0)])
    boxes, future, valid = moving(46.0, 0.0, 10.0)
    no_map = np.zeros((0, 10, 2), np.float32), np.zeros(0, int), np.zeros(0, bool)
    args = (trajs, boxes, future, valid, np.ones(1, bool), *no_map)
    assert not conflict_labels(*args, reach=MAP_AHEAD).any()
    assert conflict_labels(*args, reach=MAP_AHEAD, brake=4.0).tolist() == [True, False]


def test_off_road_is_more_than_half_a_lane_from_every_centreline():
    lanes = np.stack([np.stack([np.linspace(-20, MAP_AHEAD, 10), np.full(10, y)], -1) for y in (0.0, 4.0)])
    trajs = np.stack([straight(20.0), straight(20.0, lateral_end=4.0), straight(20.0, lateral_end=-3.0)])
    assert off_road(trajs, lanes, MAP_AHEAD).tolist() == [False, False, True]


def test_perceived_conflicts_use_confident_predictions_and_their_likely_motion():
    trajs = np.stack([straight(20.0), straight(20.0, lateral_end=4.0), straight(20.0, lateral_end=-3.0)])
    q, modes = 3, 2
    stopped = np.zeros((6, 2))
    away = np.cumsum(np.full((6, 2), [10.0, 0.0]), axis=0)
    perception = {
        # agent 0: 40 m ahead in our lane, mode 1 (standing) most likely; agent 1 in the left lane,
        # but not believed to exist; agent 2: padding far away.
        "agent_logits": np.array([4.0, -4.0, -6.0]),
        "agent_boxes": np.array([[40, 0, 5, 2, 1, 0], [40, 4, 5, 2, 1, 0], [300, 0, 5, 2, 1, 0]], np.float32),
        "agent_motion": np.stack([np.stack([away, stopped])] * q).astype(np.float32),  # (Q, modes, T, 2)
        "agent_mode_logits": np.array([[0.0, 2.0]] * q),
        "map_logits": np.array([[3.0, -3.0], [3.0, -3.0], [-3.0, 3.0]]),  # two lanes, one boundary
        "map_points": np.stack(
            [np.stack([np.linspace(-20, MAP_AHEAD, 10), np.full(10, y)], -1) for y in (0.0, 4.0, -2.0)]
        ).astype(np.float32),
    }
    assert perception["agent_motion"].shape == (q, modes, 6, 2)
    flags = perceived_conflicts(trajs, perception, reach=MAP_AHEAD)
    assert flags.tolist() == [True, False, True]  # blocked lane; free left lane; off the road
    # The ground-truth labeller agrees when given the same scene as truth.
    truth = conflict_labels(
        trajs,
        perception["agent_boxes"][:1],
        stopped[None].astype(np.float32),
        np.ones((1, 6), bool),
        np.ones(1, bool),
        perception["map_points"][:2],
        np.zeros(2, np.int64),
        np.ones(2, bool),
        MAP_AHEAD,
    )
    assert truth.tolist() == flags.tolist()
