"""Ray Serve scale-out: a real local Ray cluster on this machine running two replicas of the app."""

import json

import numpy as np
import pytest
from pydantic import ValidationError

from tests.conftest import free_port
from vadv2.service.ray_serve import app_builder, deployment_options


def test_arguments_split_into_deployment_options_and_replica_settings():
    options, env = deployment_options(
        {"min_replicas": 1, "max_replicas": 3, "threads": 1, "max_batch_size": 2}
    )
    assert options["autoscaling_config"] == {
        "min_replicas": 1,
        "max_replicas": 3,
        "target_ongoing_requests": 2.0,
    }
    assert "num_replicas" not in options
    # gRPC off in replicas: each would bind the same port.
    assert env == {"VADV2_ALLOW_GRPC": "false", "VADV2_THREADS": "1", "VADV2_MAX_BATCH_SIZE": "2"}
    assert options["ray_actor_options"] == {"num_cpus": 1.0, "runtime_env": {"env_vars": env}}
    assert options["max_queued_requests"] == 32  # bounded: beyond it Ray's proxy answers 503
    assert deployment_options({"num_replicas": 2})[0]["num_replicas"] == 2
    with pytest.raises(ValueError, match="unknown arguments"):
        deployment_options({"replicas": 2})
    with pytest.raises(ValidationError):
        deployment_options({"max_batch_size": 0})  # a bad setting fails before any replica starts


def test_two_replicas_serve_plans_and_share_the_load(tiny_model_dir, tmp_path, monkeypatch):
    # Ray's proxy must answer its readiness check within 5 s by default; a loaded 2-core machine
    # can miss that while the replicas import, and Ray then kills the proxy.
    monkeypatch.setenv("RAY_SERVE_PROXY_READY_CHECK_TIMEOUT_S", "30")
    monkeypatch.setenv("RAY_SERVE_PROXY_HEALTH_CHECK_TIMEOUT_S", "30")
    import ray
    from ray import serve
    from vadv2_client import PlannerClient
    from vadv2_client import ValidationError as PlanValidationError
    from vadv2_client.loadtest import main as loadtest

    port = free_port()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        serve.start(http_options={"host": "127.0.0.1", "port": port})
        app = app_builder(
            {"num_replicas": 2, "num_cpus": 0.5, "threads": 1, "model_dir": str(tiny_model_dir)}
        )
        serve.run(app, name="vadv2", route_prefix="/")
        url = f"http://127.0.0.1:{port}"
        with PlannerClient(url) as client:
            assert client.ready()
            info = client.model_info()
            rng = np.random.default_rng(0)
            scene = {
                g["name"]: rng.normal(size=(g["default_size"], g["d_model"])).astype(np.float32)
                for g in info["scene_groups"]
            }
            plan = client.plan(scene, [20.0, 0, 0, 0, 0], top_k=3)
            assert plan.trajectories.shape == (3, info["num_waypoints"], 2)
            assert np.all(np.diff(plan.probabilities) <= 0)
            with pytest.raises(PlanValidationError) as refused:
                client.plan(scene, [20.0])
            # Validation errors come through Ray unchanged: the status and the field in the envelope.
            assert refused.value.status == 422 and refused.value.field.startswith("ego_state"), (
                refused.value.field
            )
        out = tmp_path / "load.json"
        assert (
            loadtest(
                ["--url", url, "--mode", "closed", "--concurrency", "4", "--duration", "6", "--out", str(out)]
            )
            == 0
        )
        point = json.loads(out.read_text())["points"][0]
        assert point["errors"] == {} and point["ok"] > 10
        # Both replicas answered, neither only a token share.
        assert len(point["instances"]) == 2, point["instances"]
        assert min(point["instances"].values()) >= 0.2 * point["ok"], point["instances"]

        # Backpressure: one replica holding one request with a one-slot Ray queue, loaded far
        # beyond what it serves, refuses the excess with 503 (Ray) or 429 (ours), never hangs.
        # 200 requests in 1 s are far beyond one slot, and few enough that Ray's proxy drains the
        # refusals on a 2-core machine busy with other work (600 at a 10 s client timeout: a third
        # timed out at the client; at 60 s a few became the proxy's own 504 after ~30 s).
        serve.delete("vadv2")
        app = app_builder(
            {
                "num_replicas": 1,
                "num_cpus": 0.5,
                "threads": 1,
                "model_dir": str(tiny_model_dir),
                "max_ongoing_requests": 1,
                "max_queued_requests": 1,
            }
        )
        serve.run(app, name="vadv2", route_prefix="/")
        assert (
            loadtest(
                [
                    "--url",
                    url,
                    "--mode",
                    "open",
                    "--rate",
                    "200",
                    "--duration",
                    "1",
                    "--payload",
                    "images",
                    "--timeout",
                    "60",
                    "--out",
                    str(out),
                ]
            )
            == 0
        )
        point = json.loads(out.read_text())["points"][0]
        assert point["ok"] > 0 and set(point["errors"]) <= {"503", "429"} and point["errors"], point
    finally:
        serve.shutdown()
        ray.shutdown()
