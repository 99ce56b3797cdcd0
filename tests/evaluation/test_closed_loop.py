import json
import shutil

import numpy as np
import pytest

from tests.conftest import LiveServer
from vadv2.contract.config import VADv2Config
from vadv2.contract.manifest import Manifest
from vadv2.evaluation.closed_loop import control, scoring
from vadv2.evaluation.closed_loop.episode import POLICIES, SEED_BASE, PlannerSource
from vadv2.evaluation.closed_loop.planners import local_plan
from vadv2.evaluation.evaluate import main as evaluate
from vadv2.models.data.highway import to_ego


def _ego_on_empty_road(speed: float):
    import vadv2.models.data.highway as hw

    env = hw.make_env("highway-fast-v0", VADv2Config(), 20.0, {"lanes_count": 3, "vehicles_count": 0})
    env.reset(seed=0)
    ego = hw.install_expert(env, np.random.default_rng(0), cls=control.loop_ego_class())
    ego.speed = speed
    ego.scoring = True
    return env, ego


def test_planner_source_is_a_url_or_a_model_directory():
    assert str(PlannerSource(url="http://127.0.0.1:8000")) == "url http://127.0.0.1:8000"
    for both_or_neither in ({}, {"url": "http://x", "model_dir": "m"}):
        with pytest.raises(ValueError, match="a url or a model directory"):
            PlannerSource(**both_or_neither)


def test_local_plan_is_an_sdk_plan_that_drives():
    traj = np.zeros((2, 6, 2), np.float32)
    plan = local_plan(traj, np.array([0.7, 0.3]), "oracle", 0.5)
    assert plan.use_learned and np.array_equal(plan.learned_trajectory(), traj[0])
    assert plan.times.tolist() == [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
    assert plan.confidence.top1 == pytest.approx(0.7) and plan.confidence.margin == pytest.approx(0.4)
    assert plan.sources == ["oracle", "oracle"]


def test_plan_to_world_inverts_the_ego_frame():
    traj = np.array([[10.0, 1.0], [20.0, 3.0]], np.float32)  # forward and to the left
    pos, heading = np.array([100.0, 8.0]), 0.3
    plan = control.plan_to_world(traj, pos, heading, 0.5)
    assert plan[:, 0].tolist() == [0.0, 0.5, 1.0]
    np.testing.assert_allclose(to_ego(plan[1:, 1:], pos, heading), traj, atol=1e-5)
    # Left in the ego frame is -y in highway-env's world frame when heading along +x.
    assert control.plan_to_world(traj, pos, 0.0, 0.5)[1, 2] < pos[1]


def test_controller_tracks_a_replanned_lane_change_and_the_plan_speed():
    env, ego = _ego_on_empty_road(25.0)
    x0, y0 = ego.position.copy()

    def lane_change(x):  # 4 m to the left (world -y) over 75 m, a smooth cubic
        u = np.clip((x - x0 - 20) / 75, 0, 1)
        return y0 - 4 * (3 * u**2 - 2 * u**3)

    errors = []
    for _ in range(24):  # 12 s, replanned every 0.5 s from the current pose, as the loop does
        xs = ego.position[0] + 20.0 * 0.5 * np.arange(1, 7)  # the plan asks for 20 m/s
        world = np.stack([xs, lane_change(xs)], -1)
        ego.follow(
            control.plan_to_world(to_ego(world, ego.position, ego.heading), ego.position, ego.heading, 0.5)
        )
        env.unwrapped.enable_auto_render = False
        env.step(None)
        errors.append(ego.position[1] - lane_change(ego.position[0]))
    assert np.max(np.abs(errors)) < 0.5  # stays within half a metre of the path throughout
    assert abs(errors[-1]) < 0.05 and abs(ego.heading) < 0.01  # and settles in the new lane
    assert ego.speed == pytest.approx(20.0, abs=0.3)
    assert ego.progress > 200 and ego.offroad_s == 0.0
    env.close()


def test_handing_back_to_the_rule_based_planner_keeps_the_current_lane():
    env, ego = _ego_on_empty_road(25.0)
    ego.follow(
        control.plan_to_world(
            np.array([[12.0 * k, 1.0 * k] for k in range(1, 7)], np.float32), ego.position, ego.heading, 0.5
        )
    )
    for _ in range(8):
        env.unwrapped.enable_auto_render = False
        env.step(None)
    lane_now = ego.lane_index
    ego.follow(None)
    assert ego.target_lane_index == lane_now  # MOBIL restarts from where the learned plan left it


def test_closed_loop_smoke_with_the_tiny_model(tiny_model_dir, tiny_baseline, tmp_path, monkeypatch):
    monkeypatch.setenv("VADV2_THRESHOLD_MAX", "1.0")  # the in-process pipeline reads the service's settings
    out = tmp_path / "cl.json"
    gif = tmp_path / "cl.gif"
    rc = evaluate(
        [
            "closed-loop",
            "--model-dir",
            str(tiny_model_dir),
            "--baseline",
            str(tiny_baseline),
            "--episodes",
            "2",
            "--duration",
            "4",
            "--workers",
            "1",
            "--threshold",
            "1.0",
            "--thresholds",
            "0.0",
            "--conflict-threshold",
            "0.5",
            "--env",
            "highway-2lane,merge",
            "--out",
            str(out),
            "--gif",
            str(gif),
            "--gif-policy",
            "vadv2-filter",
        ]
    )
    assert rc == 0
    report = json.loads(out.read_text())
    pols = report["policies"]
    assert list(pols) == list(POLICIES)
    assert pols["expert"]["route_completion"] == 1.0 and pols["expert"]["fallback_rate"] == 0.0
    # No top-1 probability reaches 1, so switching hands every step to the rule-based planner:
    # it must then drive exactly like the expert on the same seeds.
    assert pols["vadv2-switch"]["fallback_rate"] == 1.0
    episodes = json.loads(out.with_suffix(".episodes.json").read_text())
    by = {(e["policy"], e["threshold"], e["seed"]): e for e in episodes}
    for seed in (SEED_BASE["test"], SEED_BASE["test"] + 1):
        assert by[("vadv2-switch", 1.0, seed)]["progress_m"] == by[("expert", 1.0, seed)]["progress_m"]
        assert by[("vadv2", 1.0, seed)]["planning_steps"] > 0
    assert pols["vadv2"]["fallback_rate"] == 0.0 and pols["vadv2"]["latency_ms_p50"] > 0
    assert [row["threshold"] for row in report["threshold_study"]] == [0.0, 1.0]
    assert report["threshold_study"][0]["fallback_rate"] == 0.0
    assert set(report["targets"]) >= {
        "oracle_no_collision_no_offroad_progress_ge_97pct",
        "vadv2_driving_score_ge_1.14x_deterministic",
        "switch_collisions_le_2pct_at_fallback_le_10pct",
    }
    # merge-v0 has no step cap of its own: --duration must still end every episode.
    assert all(e["duration_s"] <= 4.0 + 1e-6 for e in episodes)
    assert pols["oracle"]["collision_rate"] == 0.0 and pols["oracle"]["offroad_rate"] == 0.0
    assert out.with_suffix(".md").read_text().startswith("Planning at 2 Hz.")
    assert report["conflict_threshold"] == 0.5
    assert "| vadv2-switch (threshold 1, conflict > 0.5) |" in out.with_suffix(".md").read_text()
    assert report["plan_hz"] == 2 and 0.0 <= pols["vadv2"]["comfort"] <= 1.0
    top1_steps = sum(e["planning_steps"] for e in episodes if e["policy"] == "vadv2")
    assert report["switching_signal"]["steps"] == top1_steps > 0
    assert out.with_suffix(".png").stat().st_size > 1000
    from PIL import Image

    with Image.open(gif) as img:
        assert img.n_frames >= 6 and img.size == (720, 160)


def test_closed_loop_through_the_real_service(live_server, tmp_path):
    out = tmp_path / "cl.json"
    rc = evaluate(
        [
            "closed-loop",
            "--url",
            live_server.url,
            "--policies",
            "vadv2-filter",
            "--episodes",
            "1",
            "--duration",
            "3",
            "--workers",
            "1",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    episodes = json.loads(out.with_suffix(".episodes.json").read_text())
    episode = next(e for e in episodes if e["policy"] == "vadv2-filter")
    assert episode["planning_steps"] == len(episode["latency_ms"]) > 0
    assert "shadow" not in json.loads(out.read_text())  # the shared server has no shadow version


def test_closed_loop_reports_the_servers_shadow_figures(tiny_checkpoint, tmp_path):
    from vadv2.exporter.export import main as export_main

    root = tmp_path / "repository"
    for version in ("1", "2"):  # the same checkpoint twice: the shadow must agree on every plan
        argv = [str(tiny_checkpoint), "--out", str(root), "--version", version, "--no-int8"]
        assert export_main([*argv, "--parity-samples", "8"]) == 0
    server = LiveServer(None, model_repository=root, shadow_version="2", version_policy="specific:1")
    out = tmp_path / "cl.json"
    try:
        argv = ["closed-loop", "--url", server.url, "--policies", "vadv2", "--episodes", "1"]
        assert evaluate([*argv, "--duration", "3", "--workers", "1", "--out", str(out)]) == 0
    finally:
        server.stop()
    shadow = json.loads(out.read_text())["shadow"]
    assert (shadow["primary_version"], shadow["shadow_version"]) == ("1", "2")
    assert shadow["compared"] > 0 and shadow["top1_agreement"] == 1.0
    assert "Shadow version 2 against primary 1" in out.with_suffix(".md").read_text()


def test_bad_arguments_fail_with_one_line(tiny_model_dir, capsys):
    assert evaluate(["closed-loop", "--model-dir", str(tiny_model_dir), "--policies", "vadv2,teleport"]) == 2
    assert "unknown policies ['teleport']" in capsys.readouterr().err
    assert evaluate(["closed-loop", "--model-dir", str(tiny_model_dir), "--env-config", "[1]"]) == 2
    assert "--env-config" in capsys.readouterr().err
    assert evaluate(["closed-loop", "--model-dir", str(tiny_model_dir.parent / "missing")]) == 2
    assert "cannot read manifest" in capsys.readouterr().err
    assert evaluate(["closed-loop", "--url", "http://127.0.0.1:9", "--episodes", "1"]) == 2
    assert "http://127.0.0.1:9" in capsys.readouterr().err


def test_oracle_plan_is_what_the_expert_then_drives():
    import vadv2.models.data.highway as hw

    config = VADv2Config()
    env = hw.make_env("highway-3lane", config, 20.0)
    env.reset(seed=7)
    ego = hw.install_expert(env, np.random.default_rng(7), cls=control.loop_ego_class())
    for _ in range(4):
        env.unwrapped.enable_auto_render = False
        env.step(None)
    pose = (ego.position.copy(), float(ego.heading))
    plan, futures, crashed = hw.expert_plan(env, config.num_waypoints, config.dt)
    driven = []
    for _ in range(config.num_waypoints):
        env.unwrapped.enable_auto_render = False
        env.step(None)
        driven.append(ego.position.copy())
    assert not crashed and plan.shape == (6, 2) and plan.dtype == np.float32
    np.testing.assert_allclose(plan, to_ego(np.stack(driven), *pose), atol=1e-3)
    # Every other vehicle's future is the one the real road then shows, keyed by the real vehicle.
    real = {id(v): v for v in env.unwrapped.road.vehicles}
    for vid, snap in futures[-1].items():
        np.testing.assert_allclose(snap.position, real[vid].position, atol=1e-3)
    env.close()


def test_oracle_recovers_from_an_offset_start():
    """From 1.5 m off the lane centre, the oracle's plan heads back to it."""
    env, ego = _ego_on_empty_road(25.0)
    import vadv2.models.data.highway as hw

    ego.position[1] += 1.5  # world +y is the driver's right: the car sits right of its lane centre
    plan, _, _ = hw.expert_plan(env, 6, 0.5)
    assert plan[-1, 1] == pytest.approx(1.5, abs=0.3)  # back to the centre: 1.5 m to the left
    env.close()


def test_leaving_the_road_counts_one_excursion_as_a_plain_int():
    env, ego = _ego_on_empty_road(25.0)
    # A plan that swerves 15 m to the right (world +y) leaves the 3-lane road.
    ego.follow(
        control.plan_to_world(
            np.array([[12.0 * k, -3.0 * k] for k in range(1, 7)], np.float32), ego.position, ego.heading, 0.5
        )
    )
    for _ in range(8):
        env.unwrapped.enable_auto_render = False
        env.step(None)
    assert ego.offroad_s > 0 and ego.offroad_events == 1 and type(ego.offroad_events) is int
    env.close()


def test_infraction_score_counts_collisions_and_offroad_excursions():
    e = {"crashed": True, "offroad_events": 2}
    assert scoring.infraction_score(e) == pytest.approx(
        scoring.COLLISION_PENALTY * scoring.OFFROAD_PENALTY**2
    )
    assert scoring.infraction_score({"crashed": False, "offroad_events": 0}) == 1.0
    lo, hi = scoring.wilson(0, 50)
    assert lo == 0.0 and 0.05 < hi < 0.09  # 0 of 50 still leaves up to ~7 % plausible
    lo, hi = scoring.wilson(15, 50)
    assert lo < 0.3 < hi


@pytest.mark.parametrize("workers", ["1", "2"])
def test_sigterm_stops_a_closed_loop_run(tiny_model_dir, tmp_path, workers):
    """SDL swallows SIGTERM in a process that renders, and a pool would drain its whole queue:
    the run must stop promptly either way, with the signal's status."""
    import signal
    import subprocess
    import sys
    import time

    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "vadv2.evaluation.evaluate",
            "closed-loop",
            "--model-dir",
            str(tiny_model_dir),
            "--policies",
            "vadv2",
            "--episodes",
            "40",
            "--duration",
            "20",
            "--workers",
            workers,
            "--out",
            str(tmp_path / "cl.json"),
        ],
        stderr=subprocess.PIPE,
        text=True,
    )
    for line in proc.stderr:  # wait until episodes are running
        if "[1/" in line:
            break
    proc.send_signal(signal.SIGTERM)
    start = time.monotonic()
    assert proc.wait(timeout=60) == 128 + signal.SIGTERM
    assert time.monotonic() - start < 30  # one episode at most, never the 80 queued
    assert not (tmp_path / "cl.json").exists()


def test_planning_at_10_hz_replans_every_simulation_step(tiny_model_dir, tmp_path):
    steps, times = {}, {}
    for hz in (2, 10):
        out = tmp_path / f"cl-{hz}.json"
        argv = [
            "closed-loop",
            "--model-dir",
            str(tiny_model_dir),
            "--policies",
            "oracle,vadv2",
            "--episodes",
            "1",
        ]
        argv += [
            "--duration",
            "4",
            "--workers",
            "1",
            "--env",
            "highway-2lane",
            "--plan-hz",
            str(hz),
            "--out",
            str(out),
        ]
        assert evaluate(argv) == 0
        assert json.loads(out.read_text())["plan_hz"] == hz
        for e in json.loads(out.with_suffix(".episodes.json").read_text()):
            steps[hz, e["policy"]] = e["planning_steps"]
            times[hz, e["policy"]] = [row[0] for row in e["signals"]]
    # Planning starts once the sensor's history (frames 0.5 s apart) is full, at either rate.
    start = (Manifest.load(tiny_model_dir, verify=False).config.image_history - 1) * 0.5
    assert steps[2, "oracle"] == steps[2, "vadv2"] == round((4 - start) / 0.5)
    assert steps[10, "oracle"] == steps[10, "vadv2"] == round((4 - start) / 0.1)
    assert times[10, "vadv2"][0] == pytest.approx(start) and np.diff(times[10, "vadv2"]) == pytest.approx(0.1)
    assert times[2, "vadv2"] == pytest.approx(np.arange(start, 4, 0.5))


def test_the_sensor_sees_frames_half_a_second_apart_at_either_rate():
    from vadv2.evaluation.closed_loop.episode import sensor_stack

    frames = [np.full((2, 3), i, np.uint8) for i in range(20)]  # frame i: loop step i
    assert sensor_stack(frames, 4, 1)[:, 0, 0].tolist() == [16, 17, 18, 19]  # 2 Hz: every step
    assert sensor_stack(frames, 4, 5)[:, 0, 0].tolist() == [4, 9, 14, 19]  # 10 Hz: every fifth
    assert sensor_stack(frames[:16], 4, 5)[:, 0, 0].tolist() == [0, 5, 10, 15]  # the first full stack


def test_recovery_data_is_collected_at_the_datas_rate():
    from vadv2.evaluation.closed_loop.episode import LoopSettings, run_episode

    settings = LoopSettings(4.0, {}, None, None, 1, plan_hz=10)
    with pytest.raises(ValueError, match="2 Hz"):
        run_episode("dart", 0.0, "highway-2lane", 0, settings, VADv2Config(), labeller=lambda *a: None)


def test_the_plan_being_followed_is_sent_in_the_current_ego_frame():
    from vadv2.evaluation.closed_loop.episode import _consistency

    env, ego = _ego_on_empty_road(20.0)
    assert _consistency(ego, 1.0) == {}  # the rule-based planner drives: nothing to hold to
    straight = np.stack([20.0 * 0.5 * np.arange(1, 7), np.zeros(6)], -1).astype(np.float32)
    ego.follow(control.plan_to_world(straight, ego.position, ego.heading, 0.5))
    env.unwrapped.enable_auto_render = False
    env.step(None)  # 0.5 s along the plan
    sent = _consistency(ego, 2.0)
    rows = sent["previous_plan"]
    assert sent["consistency_weight"] == 2.0 and rows.shape == (5, 3)
    np.testing.assert_allclose(rows[:, 0], [0.5, 1.0, 1.5, 2.0, 2.5], atol=1e-6)
    np.testing.assert_allclose(rows[:, 1], 20.0 * rows[:, 0], atol=0.3)  # still ahead at the plan's speed
    np.testing.assert_allclose(rows[:, 2], 0.0, atol=0.05)
    assert _consistency(ego, 0.0) == {}
    env.close()


def test_the_post_solvers_plan_is_driven_and_rides_smoother(tiny_model_dir, tiny_baseline, tmp_path):
    # A copy of the export whose manifest names a post-solver: the loop drives with it by default.
    own = tmp_path / "own"
    shutil.copytree(tiny_model_dir, own)
    manifest = json.loads((own / "manifest.json").read_text())
    (own / "manifest.json").write_text(json.dumps({**manifest, "post_solver": {"refine_tolerance": 1.0}}))
    jerk = {}
    for model_dir, tol in ((tiny_model_dir, 0.0), (tiny_model_dir, 1.0), (own, None)):
        out = tmp_path / f"cl-refine-{tol}.json"
        argv = ["closed-loop", "--model-dir", str(model_dir), "--baseline", str(tiny_baseline)]
        argv += ["--policies", "vadv2,deterministic", "--episodes", "2", "--duration", "8", "--workers", "1"]
        argv += ["--env", "highway-2lane", *(["--refine", str(tol)] if tol is not None else [])]
        assert evaluate([*argv, "--out", str(out)]) == 0
        report = json.loads(out.read_text())
        assert report["refine_tolerance"] == (1.0 if tol is None else tol)
        assert ("post-solver" in out.with_suffix(".md").read_text().splitlines()[0]) == (tol != 0)
        jerk[tol] = {p: report["policies"][p]["mean_abs_jerk"] for p in ("vadv2", "deterministic")}
    assert jerk[None] == jerk[1.0]  # the model's own tolerance, for both learned planners
    # The tiny model's plans jump between unrelated entries; eased in from the car's motion, the
    # ride is far smoother. The baseline is refined the same way, so an A/B compares like with like.
    assert jerk[1.0]["vadv2"] < 0.6 * jerk[0.0]["vadv2"]
    assert jerk[1.0]["deterministic"] < jerk[0.0]["deterministic"]
