"""The SDK against a real vadv2-serve on loopback."""

import asyncio
import email.utils
import http.server
import json
import subprocess
import sys
import threading
import time

import httpx
import numpy as np
import pytest
from vadv2_client import (
    AsyncPlannerClient,
    DeadlineExceededError,
    OverloadedError,
    PlannerClient,
    RetryPolicy,
    ServerError,
    ValidationError,
)

from tests.conftest import LiveServer


def scene(info, seed=0):
    rng = np.random.default_rng(seed)
    return {
        g["name"]: rng.normal(size=(g["default_size"], g["d_model"])).astype(np.float32)
        for g in info["scene_groups"]
    }


EGO = {"speed": 21.0, "accel_x": 0.0, "accel_y": 0.0, "yaw_rate": 0.0, "steering": 0.0}


def test_binary_and_json_transport_agree(live_server):
    with (
        PlannerClient(live_server.url) as client,
        PlannerClient(live_server.url, binary=False) as json_client,
    ):
        assert client.health() and client.ready()
        info = client.model_info()
        s = scene(info, 1)
        a = client.plan(s, EGO, top_k=4, return_distribution=True, request_id="123")
        b = json_client.plan(s, EGO, top_k=4, return_distribution=True)
    assert (
        a.request_id == "123"
        and a.trajectories.shape == (4, 6, 2)
        and a.times.tolist() == [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
    )
    np.testing.assert_array_equal(a.indices, b.indices)
    np.testing.assert_allclose(a.distribution, b.distribution, rtol=1e-5, atol=1e-7)
    assert a.confidence.top1 == pytest.approx(float(a.probabilities[0]))
    assert (a.learned_trajectory() is not None) == a.use_learned


def test_masks_candidates_and_threshold(live_server):
    with PlannerClient(live_server.url) as client:
        info = client.model_info(vocabulary=True)
        s = scene(info, 2)
        s["agent"] = (
            np.concatenate([s["agent"], np.full((2, s["agent"].shape[1]), 50.0, np.float32)]),
            np.array([True] * len(s["agent"]) + [False] * 2),
        )
        vocab = np.asarray(info["vocabulary"], np.float32)
        plan = client.plan(s, list(EGO.values()), candidates=vocab[:2] + 0.1, confidence_threshold=0.0)
        assert plan.use_learned and plan.threshold == 0.0
        strict = client.plan(s, EGO, confidence_threshold=0.5)
        assert not strict.use_learned and strict.learned_trajectory() is None


@pytest.mark.parametrize("binary", [True, False])
def test_a_heavy_consistency_weight_holds_to_the_previous_plan(live_server, binary):
    with PlannerClient(live_server.url, binary=binary) as client:
        info = client.model_info(vocabulary=True)
        vocab = np.asarray(info["vocabulary"], np.float32)
        s = scene(info, 3)
        free = client.plan(s, EGO, top_k=3)
        held = int(free.indices[2])  # the plan being driven: the model's third choice, at its own times
        previous = np.column_stack([free.times, vocab[held]])  # (6, 3) rows of t, x, y
        plan = client.plan(s, EGO, top_k=3, previous_plan=previous, consistency_weight=100.0)
        assert int(plan.indices[0]) == held
        assert plan.confidence.top1 == pytest.approx(free.confidence.top1)  # the confidence stays the model's
        off = client.plan(s, EGO, top_k=3, previous_plan=previous, consistency_weight=0.0)
        np.testing.assert_array_equal(off.indices, free.indices)


@pytest.mark.parametrize("binary", [True, False])
def test_the_post_solver_refines_the_plan_to_drive(live_server, binary):
    with PlannerClient(live_server.url, binary=binary) as client:
        s = scene(client.model_info(), 4)
        plain = client.plan(s, EGO, top_k=2, confidence_threshold=0.0)
        plan = client.plan(s, EGO, top_k=2, confidence_threshold=0.0, refine_tolerance=1.0)
        assert plain.refined is None
        np.testing.assert_array_equal(plain.learned_trajectory(), plain.trajectories[0])
        assert plan.refined.shape == plan.trajectories[0].shape and np.isfinite(plan.refined).all()
        np.testing.assert_array_equal(plan.indices, plain.indices)  # the ranking is the model's
        assert 0.0 < np.abs(plan.refined - plan.trajectories[0]).max() < 5.0  # near the top-1, not it
        np.testing.assert_array_equal(plan.learned_trajectory(), plan.refined)
        assert client.plan(s, EGO, top_k=2, confidence_threshold=0.0, refine_tolerance=0.0).refined is None
        for bad in (0.005, 1e-323, 11.0):  # the smallest floats would overflow the solver's weight
            with pytest.raises(ValidationError) as exc:
                client.plan(s, EGO, refine_tolerance=bad)
            assert exc.value.status == 422 and exc.value.field == "refine_tolerance"


def test_images_from_array_and_png_files(live_server, tmp_path):
    from PIL import Image

    with PlannerClient(live_server.url) as client:
        info = client.model_info()
        frames = np.random.default_rng(3).integers(0, 256, info["image_shape"], dtype=np.uint8)
        a = client.plan_images(frames, EGO)
        paths = []
        for i, f in enumerate(frames):
            paths.append(tmp_path / f"f{i}.png")
            Image.fromarray(f).save(paths[-1])
        b = client.plan_images(paths, EGO)
    np.testing.assert_array_equal(a.indices, b.indices)
    assert a.timings["encoder_ms"] > 0


def test_errors_are_specific_and_4xx_is_not_retried(live_server):
    with PlannerClient(live_server.url, retry=RetryPolicy(attempts=5)) as client:
        info = client.model_info()
        with pytest.raises(ValidationError) as exc:
            client.plan(scene(info), {"speed": 1.0})
        assert exc.value.status == 422 and exc.value.field == "ego_state"
        with pytest.raises(DeadlineExceededError):
            client.plan(scene(info), EGO, deadline_ms=0.001)


class _Scripted(http.server.BaseHTTPRequestHandler):
    """A stand-in for a broken server or proxy (the SDK's boundary): answers every POST with the
    class's `answer` (status, body) after `delay` seconds, and counts the attempts."""

    answer, delay, attempts = (200, b""), 0.0, 0

    def do_POST(self):
        type(self).attempts += 1
        self.rfile.read(int(self.headers["content-length"]))
        time.sleep(self.delay)
        status, body = self.answer
        self.send_response(status)
        self.send_header("content-type", "application/json")
        self.send_header("content-length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args):
        pass


PLAN = {
    "request_id": "r",
    "trajectories": [
        {"rank": 1, "index": 0, "source": "vocabulary", "probability": 0.5,
         "waypoints": [{"t": 0.5, "x": 1.0, "y": 0.0}]}
    ],
    "confidence": {"top1": 0.5, "margin": 0.1, "normalized_entropy": 0.9},
    "decision": {"use": "learned", "threshold": 0.2, "reason": "top-1 at or above the threshold"},
    "model": {}, "timings": {},
}  # fmt: skip


@pytest.mark.parametrize(
    ("answer", "message"),
    [
        (b"<html>proxy error</html>", "answer is not a plan"),
        (json.dumps({"request_id": "r"}).encode(), "answer is not a plan (KeyError"),
        (json.dumps([1, 2]).encode(), "answer is not a plan (TypeError"),
        (json.dumps({**PLAN, "trajectories": [{**PLAN["trajectories"][0], "probability": float("nan")}]}).encode(), "NaN or Inf"),
    ],
)  # fmt: skip
def test_an_answer_that_is_not_a_plan_is_a_server_error_not_retried(answer, message):
    _Scripted.answer, _Scripted.delay = (200, json.dumps(PLAN).encode()), 0.0
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Scripted)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        with PlannerClient(f"http://127.0.0.1:{srv.server_port}", binary=False) as client:
            assert client.plan({"map": np.zeros((1, 4), np.float32)}, EGO).request_id == "r"  # the control
            _Scripted.answer, _Scripted.attempts = (200, answer), 0
            with pytest.raises(ServerError, match=message.replace("(", r"\(")):
                client.plan({"map": np.zeros((1, 4), np.float32)}, EGO)
        assert _Scripted.attempts == 1
    finally:
        srv.shutdown()


def test_a_slow_server_is_one_timeout_not_four():
    _Scripted.answer, _Scripted.delay, _Scripted.attempts = (200, json.dumps(PLAN).encode()), 1.0, 0
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Scripted)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{srv.server_port}"
        with (
            PlannerClient(url, timeout=0.3, binary=False) as client,
            pytest.raises(ServerError, match="no answer .* within the 0.3 s timeout"),
        ):
            client.plan({"map": np.zeros((1, 4), np.float32)}, EGO)
        assert _Scripted.attempts == 1
    finally:
        srv.shutdown()


def test_retry_after_reads_seconds_and_http_dates_never_negative():
    from vadv2_client.errors import _retry_after

    def after(value):
        return _retry_after(httpx.Response(503, headers={"retry-after": value}))

    assert after("3") == 3.0 and after("-5") == 0.0 and after("soon") is None and after("nan") is None
    in_ten = email.utils.formatdate(time.time() + 10, usegmt=True)
    assert 8 <= after(in_ten) <= 10
    assert after(email.utils.formatdate(time.time() - 60, usegmt=True)) == 0.0


def test_async_client_and_retries_on_overload(tiny_model_dir):
    server = LiveServer(tiny_model_dir, max_queue_size=1, max_batch_size=1, max_queue_delay_ms=0)
    try:

        async def run():
            async with (
                AsyncPlannerClient(server.url, retry=RetryPolicy(attempts=1)) as no_retry,
                AsyncPlannerClient(
                    server.url, retry=RetryPolicy(attempts=30, base_delay_s=0.02, max_delay_s=0.2)
                ) as patient,
            ):
                info = await no_retry.model_info()
                heavy = dict(candidates=np.zeros((200, 6, 2), np.float32))
                s = scene(info)
                first = await asyncio.gather(
                    *(no_retry.plan(s, EGO, **heavy) for _ in range(24)), return_exceptions=True
                )
                second = await asyncio.gather(
                    *(patient.plan(s, EGO, **heavy) for _ in range(12)), return_exceptions=True
                )
                return first, second

        first, second = asyncio.run(run())
        assert any(isinstance(r, OverloadedError) and r.retry_after >= 1 for r in first)
        # With retries honouring Retry-After and backoff, every request eventually lands.
        assert all(not isinstance(r, Exception) for r in second), [
            r for r in second if isinstance(r, Exception)
        ][:2]
    finally:
        server.stop()


def test_client_installs_without_torch_or_onnxruntime():
    import importlib.metadata as md

    requires = md.requires("vadv2-client") or []
    names = {
        r.split(";")[0].split("[")[0].split(">")[0].split("=")[0].strip().lower()
        for r in requires
        if "extra ==" not in r
    }
    assert names == {"httpx", "numpy"}
    # Importing the SDK must pull in none of the server's heavy stack (a fresh interpreter, so
    # nothing this test session already imported can hide it).
    probe = (
        "import sys, vadv2_client; print(sorted(m for m in ('torch','onnxruntime','vadv2') "
        "if m in sys.modules or any(k.startswith(m + '.') for k in sys.modules)))"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=60, check=True
    )
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_sdk_reads_the_v2_error_form(live_server):
    from vadv2_client.errors import ValidationError as PlannerValidationError

    with PlannerClient(live_server.url) as client, pytest.raises(PlannerValidationError) as err:
        client.shadow_summary()  # the shared server has no shadow version: a 404 from /v2
    assert err.value.status == 404 and err.value.field == "shadow_version" and "no shadow" in str(err.value)
