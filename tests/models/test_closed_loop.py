import json

import numpy as np
import pytest

from vadv2.models import closed_loop as cl
from vadv2.models.config import VADv2Config
from vadv2.models.data.highway import to_ego
from vadv2.models.evaluate import main as evaluate


def _ego_on_empty_road(speed: float):
    import vadv2.models.data.highway as hw

    env = hw.make_env("highway-fast-v0", VADv2Config(), 20.0, {"lanes_count": 3, "vehicles_count": 0})
    env.reset(seed=0)
    ego = hw.install_expert(env, np.random.default_rng(0), cls=cl._loop_ego_class())
    ego.speed = speed
    ego.scoring = True
    return env, ego


def test_plan_to_world_inverts_the_ego_frame():
    traj = np.array([[10.0, 1.0], [20.0, 3.0]], np.float32)  # forward and to the left
    pos, heading = np.array([100.0, 8.0]), 0.3
    plan = cl.plan_to_world(traj, pos, heading, 0.5)
    assert plan[:, 0].tolist() == [0.0, 0.5, 1.0]
    np.testing.assert_allclose(to_ego(plan[1:, 1:], pos, heading), traj, atol=1e-5)
    # Left in the ego frame is -y in highway-env's world frame when heading along +x.
    assert cl.plan_to_world(traj, pos, 0.0, 0.5)[1, 2] < pos[1]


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
        ego.follow(cl.plan_to_world(to_ego(world, ego.position, ego.heading), ego.position, ego.heading, 0.5))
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
    ego.follow(cl.plan_to_world(np.array([[12.0 * k, 1.0 * k] for k in range(1, 7)], np.float32),
                                ego.position, ego.heading, 0.5))  # fmt: skip
    for _ in range(8):
        env.unwrapped.enable_auto_render = False
        env.step(None)
    lane_now = ego.lane_index
    ego.follow(None)
    assert ego.target_lane_index == lane_now  # MOBIL restarts from where the learned plan left it


def test_closed_loop_smoke_with_the_tiny_model(tiny_model_dir, tiny_checkpoint, tmp_path, monkeypatch):
    monkeypatch.setenv("VADV2_THRESHOLD_MAX", "1.0")  # the in-process pipeline reads the service's settings
    out = tmp_path / "cl.json"
    gif = tmp_path / "cl.gif"
    rc = evaluate([
        "closed-loop", "--model-dir", str(tiny_model_dir), "--baseline", str(tiny_checkpoint), "--episodes", "2",
        "--duration", "4", "--workers", "1", "--threshold", "1.0", "--thresholds", "0.0", "--env", "highway-2lane,merge",
        "--out", str(out), "--gif", str(gif), "--gif-policy", "vadv2-filter",
    ])  # fmt: skip
    assert rc == 0
    report = json.loads(out.read_text())
    pols = report["policies"]
    assert list(pols) == list(cl.POLICIES)
    assert pols["expert"]["route_completion"] == 1.0 and pols["expert"]["fallback_rate"] == 0.0
    # No top-1 probability reaches 1, so switching hands every step to the rule-based planner:
    # it must then drive exactly like the expert on the same seeds.
    assert pols["vadv2-switch"]["fallback_rate"] == 1.0
    by = {(e["policy"], e["threshold"], e["seed"]): e for e in report["episodes"]}
    for seed in (cl.SEED_BASE["test"], cl.SEED_BASE["test"] + 1):
        assert by[("vadv2-switch", 1.0, seed)]["progress_m"] == by[("expert", 1.0, seed)]["progress_m"]
        assert by[("vadv2", 1.0, seed)]["planning_steps"] > 0
    assert pols["vadv2"]["fallback_rate"] == 0.0 and pols["vadv2"]["latency_ms_p50"] > 0
    assert [row["threshold"] for row in report["threshold_study"]] == [0.0, 1.0]
    assert report["threshold_study"][0]["fallback_rate"] == 0.0
    assert set(report["targets"]) >= {
        "switch_collisions_not_above_expert",
        "vadv2_driving_score_at_least_1.14x_deterministic",
    }
    assert out.with_suffix(".md").read_text().startswith("| policy |")
    assert out.with_suffix(".png").stat().st_size > 1000
    from PIL import Image

    with Image.open(gif) as img:
        assert img.n_frames >= 6 and img.size == (720, 160)


def test_closed_loop_through_the_real_service(live_server, tmp_path):
    out = tmp_path / "cl.json"
    rc = evaluate(["closed-loop", "--url", live_server.url, "--policies", "vadv2-filter", "--episodes", "1",
                   "--duration", "3", "--workers", "1", "--out", str(out)])  # fmt: skip
    assert rc == 0
    report = json.loads(out.read_text())
    episode = next(e for e in report["episodes"] if e["policy"] == "vadv2-filter")
    assert episode["planning_steps"] == len(episode["latency_ms"]) > 0


def test_bad_arguments_fail_with_one_line(tiny_model_dir, capsys):
    assert evaluate(["closed-loop", "--model-dir", str(tiny_model_dir), "--policies", "vadv2,teleport"]) == 2
    assert "unknown policies ['teleport']" in capsys.readouterr().err
    assert evaluate(["closed-loop", "--model-dir", str(tiny_model_dir), "--env-config", "[1]"]) == 2
    assert "--env-config" in capsys.readouterr().err
    assert evaluate(["closed-loop", "--model-dir", str(tiny_model_dir.parent / "missing")]) == 2
    assert "cannot read manifest" in capsys.readouterr().err
    assert evaluate(["closed-loop", "--url", "http://127.0.0.1:9", "--episodes", "1"]) == 2
    assert "http://127.0.0.1:9" in capsys.readouterr().err
