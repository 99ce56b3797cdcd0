"""Closed-loop scoring on plain numbers: the threshold rule, the comfort score, the switching signal."""

import numpy as np
import pytest

from vadv2.evaluation.closed_loop import scoring


def test_the_threshold_has_the_fewest_collisions_then_the_least_fallback():
    def row(t, collisions, fallback, ds):
        return {"threshold": t, "collision_rate": collisions, "fallback_rate": fallback, "driving_score": ds}

    study = [row(0.1, 0.018, 0.05, 0.988), row(0.15, 0.0, 0.104, 0.9970), row(0.2, 0.0, 0.149, 0.9974)]
    assert scoring.recommend_threshold(study) == 0.15  # a tie on collisions: less fallback, not more DS
    assert scoring.recommend_threshold(study, max_fallback=0.08) == 0.1
    assert scoring.recommend_threshold(study, max_fallback=0.01) is None


def test_comfort_score_counts_the_samples_inside_nuplans_bounds():
    t = np.arange(0, 10, 0.1)
    cruise = scoring.comfort_score(t, np.full_like(t, 25.0), np.zeros_like(t))
    assert cruise == 1.0
    # Braking at 6 m/s^2 for the second half: beyond nuPlan's -4.05 m/s^2.
    speed = np.where(t < 5, 25.0, 25.0 - 6.0 * (t - 5))
    assert 0.4 < scoring.comfort_score(t, speed, np.zeros_like(t)) < 0.6
    # A lane change of 3.5 m over 5 s at 25 m/s is within every bound.
    u = np.clip((t - 2) / 5, 0, 1)
    lateral_speed = 3.5 * 6 * (u - u**2) / 5
    assert scoring.comfort_score(t, np.full_like(t, 25.0), np.arctan2(lateral_speed, 25.0)) == 1.0


def test_auroc_is_the_chance_an_alarming_step_outranks_a_quiet_one():
    positive = np.array([True, True, False, False])
    assert scoring.auroc(np.array([0.9, 0.8, 0.1, 0.2]), positive) == 1.0
    assert scoring.auroc(np.array([0.1, 0.2, 0.9, 0.8]), positive) == 0.0
    assert scoring.auroc(np.full(4, 0.5), positive) == 0.5
    assert scoring.auroc(np.array([0.3, 0.2]), np.array([True, True])) is None


def test_signal_quality_marks_the_steps_within_3_s_of_an_incident():
    def episode(signals, crash=None, offroad=()):
        return {
            "signals": signals,
            "crashed": crash is not None,
            "crash_time_s": crash,
            "offroad_starts_s": list(offroad),
        }

    # Confidence falls before the crash at 5 s and before the excursion at 12 s; the clean
    # episode stays confident but for one step.
    crashed = episode([[t, 0.9 if t < 2 else 0.1, 0.5, 0.2] for t in (1.5, 2.0, 3.0, 4.0, 5.0)], crash=5.0)
    wandered = episode(
        [[t, 0.8 if t < 9 else 0.15, 0.4, 0.3] for t in (8.0, 9.0, 10.0, 11.5)], offroad=[12.0]
    )
    clean = episode([[t, 0.05 if t == 3.0 else 0.7, 0.3, 0.3] for t in np.arange(1.5, 10, 0.5).tolist()])
    # A crash before the first plan (vehicles spawned on the ego) has no step to score.
    spawned = episode([], crash=0.0)
    q = scoring.signal_quality([crashed, wandered, spawned, clean], threshold=0.2)
    assert q["steps"] == 5 + 4 + 17 and q["steps_before_incident"] == 4 + 3  # 1.5 s is 3.5 s before
    assert q["top1"]["auroc"] > 0.9
    assert q["margin"]["auroc"] < q["top1"]["auroc"]  # the margin here says nothing
    assert q["clean_fallback_at_threshold"] == pytest.approx(1 / 17)


def test_signal_quality_reads_the_conflict_column_and_skips_it_where_missing():
    def episode(signals, crash=None):
        return {
            "signals": signals,
            "crashed": crash is not None,
            "crash_time_s": crash,
            "offroad_starts_s": [],
        }

    # The conflict mass rises within 3 s of the crash while the top-1 stays flat.
    crashed = episode([[t, 0.5, 0.2, 0.3, 0.9 if t >= 2 else 0.1] for t in (1.0, 2.0, 3.0, 4.0)], crash=5.0)
    clean = episode([[t, 0.5, 0.2, 0.3, 0.1] for t in (1.0, 2.0, 3.0, 4.0)])
    q = scoring.signal_quality([crashed, clean], threshold=0.2)
    assert q["conflict"]["auroc"] == 1.0 and q["top1"]["auroc"] == 0.5
    # A step without perception (None) leaves the signal out; four-column reports still read.
    lacking = episode([[1.0, 0.5, 0.2, 0.3, None], [2.0, 0.4, 0.2, 0.3, 0.2]], crash=3.0)
    assert scoring.signal_quality([lacking, clean], 0.2)["conflict"]["auroc"] is None
    old = episode([[1.0, 0.5, 0.2, 0.3], [4.0, 0.1, 0.2, 0.3]], crash=5.0)
    q = scoring.signal_quality([old], 0.2)
    assert q["top1"]["auroc"] == 1.0 and q["conflict"]["auroc"] is None
