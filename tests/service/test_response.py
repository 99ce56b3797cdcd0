"""The confidence block of a response (top-1, margin, normalised entropy and conflict mass of one
distribution) and the learned/fallback decision made from it."""

import math
import time
from dataclasses import replace

import numpy as np
import pytest

from vadv2.contract.conflict import CONFLICT_TOP, MAP_AHEAD, conflict_mass
from vadv2.service.engine import load_manifest
from vadv2.service.pipeline import decode
from vadv2.service.protocol import PlanRequest
from vadv2.service.response import confidence_of, encode
from vadv2.service.settings import Settings


def test_confidence_of_uniform_one_hot_and_single():
    uniform = confidence_of(np.full(8, 0.125, np.float32))
    assert (uniform.top1, uniform.margin) == (0.125, 0.0)
    assert uniform.normalized_entropy == pytest.approx(1.0, rel=1e-6)
    one_hot = confidence_of(np.eye(5, dtype=np.float32)[3])
    assert (one_hot.top1, one_hot.margin, one_hot.normalized_entropy) == (1.0, 1.0, 0.0)  # 0 log 0 = 0
    single = confidence_of(np.array([1.0], np.float32))  # no runner-up: margin is top-1
    assert (single.top1, single.margin, single.normalized_entropy) == (1.0, 1.0, 0.0)


def test_confidence_of_a_large_uniform_distribution_is_at_most_1():
    for n in (4096, 16384, 65536):
        entropy = confidence_of(np.full(n, 1.0 / n, np.float32)).normalized_entropy
        assert entropy == pytest.approx(1.0, abs=1e-6) and entropy <= 1.0 + 1e-7, (n, entropy)


def test_confidence_of_two_way_tie_has_no_margin():
    conf = confidence_of(np.array([0.1, 0.4, 0.1, 0.4], np.float32))
    assert conf.top1 == pytest.approx(0.4) and conf.margin == 0.0
    expected = -(2 * 0.1 * math.log(0.1) + 2 * 0.4 * math.log(0.4)) / math.log(4)
    assert conf.normalized_entropy == pytest.approx(expected, rel=1e-5)


def straight(lateral_end: float) -> np.ndarray:
    """(T, 2) at 20 m/s for 3 s, drifting linearly to `lateral_end` metres left."""
    k = np.arange(1, 7)
    return np.stack([10.0 * k, lateral_end * k / 6], -1).astype(np.float32)


def one_car_ahead(steps: int = 6) -> dict[str, np.ndarray]:
    """The encoder's perception of one car standing 40 m ahead in our lane; lanes at y = 0 and y = 4."""
    return {
        "agent_logits": np.array([4.0]),
        "agent_boxes": np.array([[40, 0, 5, 2, 1, 0]], np.float32),
        "agent_motion": np.zeros((1, 1, steps, 2), np.float32),  # (Q, modes, T, 2)
        "agent_mode_logits": np.zeros((1, 1)),
        "map_logits": np.array([[3.0, -3.0], [3.0, -3.0]]),
        "map_points": np.stack(
            [np.stack([np.linspace(-20, MAP_AHEAD, 10), np.full(10, y)], -1) for y in (0.0, 4.0)]
        ),
    }


def test_conflict_mass_sums_the_likely_plans_that_meet_the_perceived_scene():
    perception = one_car_ahead()
    blocked, left, off = straight(0.0), straight(4.0), straight(-3.0)
    trajs = np.stack([blocked, left, off])  # (3, T, 2)
    probs = np.array([0.5, 0.3, 0.2], np.float32)
    assert conflict_mass(probs, trajs, perception) == pytest.approx(0.7)  # blocked + off-road
    assert conflict_mass(probs, trajs, perception, flags=np.array([False, True, False])) == pytest.approx(0.3)
    # Only the CONFLICT_TOP most probable count: a conflicting entry below them adds nothing.
    n = CONFLICT_TOP + 1
    many = np.stack([left] * (n - 1) + [blocked])  # (n, T, 2)
    likely_first = np.r_[np.full(n - 1, 0.999 / (n - 1)), 0.001].astype(np.float32)
    assert conflict_mass(likely_first, many, perception) == 0.0
    blocked_first = np.r_[np.full(n - 1, 0.5 / (n - 1)), 0.5].astype(np.float32)
    assert conflict_mass(blocked_first, many, perception) == pytest.approx(0.5)
    # Every likely plan conflicts: the float32 sum may pass 1, the mass never does (a conflict
    # threshold of 1 means never).
    crowded = np.full(CONFLICT_TOP, np.float32(1.0) / CONFLICT_TOP * (1 + 1e-6), np.float32)
    assert crowded.sum() > 1.0
    assert conflict_mass(crowded, np.stack([blocked] * CONFLICT_TOP), perception) == 1.0


@pytest.fixture
def plan_one_car_ahead(tiny_model_dir):
    """An image request answered from a fixed model output: the vocabulary is the blocked, the
    left-lane and the off-road plan (p 0.5, 0.3, 0.2), the perception `one_car_ahead`."""
    info = load_manifest(tiny_model_dir)
    steps = info.manifest.config.num_waypoints
    info = replace(info, vocabulary=np.stack([straight(0.0), straight(4.0), straight(-3.0)])[:, :steps])
    row = {
        "probabilities": np.array([0.5, 0.3, 0.2], np.float32),
        "candidate_probabilities": np.zeros(0, np.float32),
        **one_car_ahead(steps),
    }
    images = np.zeros(info.spec.image_shape, np.uint8)
    settings = Settings(model_dir=tiny_model_dir)

    def plan(previous_plan=None, **options):
        request = PlanRequest(navi=0, ego_state=[20, 0, 0, 0, 0], confidence_threshold=0.0, **options)
        arrays = {"images": images, **({} if previous_plan is None else {"previous_plan": previous_plan})}
        job = decode(request, arrays, info, settings, time.monotonic())
        return encode(job, row, info, time.monotonic())

    return plan


def test_the_conflict_threshold_hands_over_where_the_likely_plans_meet_the_scene(plan_one_car_ahead):
    default = plan_one_car_ahead()
    assert default.confidence.conflict == pytest.approx(0.7)  # the blocked and the off-road plan
    # The server's default never falls back on the conflict mass.
    assert (default.decision.use, default.decision.conflict_threshold) == ("learned", 1.0)
    below = plan_one_car_ahead(conflict_threshold=0.6)
    assert below.decision.use == "fallback"
    assert "conflict mass 0.7000 > conflict threshold 0.6000" in below.decision.reason
    assert below.trajectories[0].index == 0  # the ranking is the model's either way
    assert plan_one_car_ahead(conflict_threshold=0.7).decision.use == "learned"  # at the threshold it drives


def test_the_rule_filter_ranks_the_clear_plan_first_and_keeps_the_models_confidence(plan_one_car_ahead):
    filtered = plan_one_car_ahead(rule_filter=True, top_k=3)
    assert filtered.rule_filter.model_dump() == {"dropped": 2, "kept": 1, "all_conflicting": False}
    assert [t.index for t in filtered.trajectories] == [1]  # only the left-lane plan is clear
    assert filtered.confidence == plan_one_car_ahead().confidence


def test_with_consistency_the_conflict_mass_is_over_the_plans_the_ranking_follows(plan_one_car_ahead):
    """Held to the clear left-lane plan, the car drives it: the likely plans it is about to follow
    no longer conflict, though the model's own probabilities (top-1 0.5, blocked) are unchanged."""
    left = straight(4.0)
    held = np.column_stack([(np.arange(len(left)) + 1) * 0.5, left]).astype(np.float32)  # (T, 3) t, x, y
    free = plan_one_car_ahead(previous_plan=held, consistency_weight=5.0)
    assert free.trajectories[0].index == 1
    assert free.confidence.top1 == pytest.approx(0.5)
    assert (
        free.confidence.conflict < 0.01
    )  # p * exp(-5 d): the blocked and off-road plans are 4 m and 7 m away
    assert plan_one_car_ahead(
        previous_plan=held, consistency_weight=5.0, conflict_threshold=0.1
    ).decision.use == ("learned")
