"""GrpcPlannerClient against a real vadv2-serve on loopback: the same Plan as /plan over HTTP."""

import numpy as np
import pytest
from vadv2_client import (
    DeadlineExceededError,
    GrpcPlannerClient,
    OverloadedError,
    PlannerClient,
    RetryPolicy,
    ValidationError,
)

from tests.clients.test_sdk import EGO, scene


def test_grpc_plans_as_http_does(live_server):
    with PlannerClient(live_server.url) as http, GrpcPlannerClient(live_server.grpc_url) as client:
        assert client.ready()
        info = http.model_info()
        s = scene(info, 5)
        a = http.plan(s, EGO, top_k=4, return_distribution=True)
        b = client.plan(s, EGO, top_k=4, return_distribution=True, request_id="over-grpc")
        frames = np.random.default_rng(3).integers(0, 256, info["image_shape"], dtype=np.uint8)
        c, d = http.plan_images(frames, EGO), client.plan_images(frames, EGO)
    assert b.request_id == "over-grpc" and b.model == a.model
    np.testing.assert_array_equal(a.indices, b.indices)
    np.testing.assert_allclose(a.probabilities, b.probabilities, atol=1e-6)
    np.testing.assert_allclose(a.distribution, b.distribution, atol=1e-6)
    assert a.decision == b.decision and a.confidence.top1 == pytest.approx(b.confidence.top1, abs=1e-6)
    np.testing.assert_array_equal(c.indices, d.indices)
    assert d.timings["encoder_ms"] > 0


def test_grpc_errors_are_the_sdks_and_deadlines_are_the_calls(live_server):
    with GrpcPlannerClient(live_server.grpc_url, retry=RetryPolicy(attempts=5)) as client:
        info = PlannerClient(live_server.url).model_info()
        s = scene(info)
        with pytest.raises(ValidationError) as exc:
            client.plan(s, EGO, navi="fly")
        assert exc.value.field == "navi" and exc.value.type == "validation_error"
        with pytest.raises(ValidationError) as exc:
            client.plan({"map": s["map"]}, EGO)
        assert exc.value.field == "scene"
    with (
        GrpcPlannerClient(live_server.grpc_url, timeout=1e-4) as client,  # shorter than a round trip
        pytest.raises(DeadlineExceededError),
    ):
        client.plan(s, EGO)
    with GrpcPlannerClient(live_server.grpc_url, model="other") as client:
        with pytest.raises(ValidationError) as exc:
            client.plan(s, EGO)
        assert exc.value.status == 404


def test_unreachable_server_is_overloaded_after_retries():
    from tests.conftest import free_port

    with GrpcPlannerClient(f"127.0.0.1:{free_port()}", timeout=1, retry=RetryPolicy(attempts=2)) as client:
        assert not client.ready()
        with pytest.raises(OverloadedError):
            client.plan({"map": np.zeros((1, 8), np.float32)}, EGO)
