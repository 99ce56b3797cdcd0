"""The serving benchmarks' own pieces that a run would only reach minutes in."""

import asyncio
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

BENCHMARKS = Path(__file__).resolve().parents[2] / "clients" / "benchmarks"
SERVING = BENCHMARKS / "serving.py"


def load(name: str):
    spec = importlib.util.spec_from_file_location(f"{name}_benchmark", BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def overhead():
    # overhead.py imports serving.py as a script beside it does.
    sys.path.insert(0, str(BENCHMARKS))
    try:
        yield load("overhead")
    finally:
        sys.path.remove(str(BENCHMARKS))


def test_the_litserve_peer_app_is_valid_python():
    """The LitServe peer is a script kept as a string and written out at run time; an edit that
    broke it (an import pasted in at column 0) only showed when the peer failed to start."""
    compile(load("serving").LITSERVE_APP, "litserve_app.py", "exec")


def test_cores_are_two_different_allowed_ones(overhead):
    pick = overhead.pick_cores
    assert pick({0, 1, 2, 3}, None, None) == (0, 1)
    assert pick({2, 5}, None, None) == (2, 5)
    assert pick({0, 1, 2}, 2, None) == (2, 0) and pick({0, 1, 2}, None, 0) == (1, 0)
    assert pick({0, 1, 2}, 2, 1) == (2, 1)
    for available, server, client, message in [
        ({3}, None, None, "needs two cores"),
        ({0, 1}, 1, 1, "must differ"),
        ({0, 1}, 4, None, "--server-core 4 is not a core"),
        ({0, 1}, None, 7, "--client-core 7 is not a core"),
    ]:
        with pytest.raises(ValueError, match=message):
            pick(available, server, client)


def test_the_v2_body_is_what_tritonclient_http_sends(overhead, info):
    import tritonclient.http as triton_http

    tensors = overhead.scene_inputs(info)
    inputs = []
    for name, arr in tensors.items():
        t = triton_http.InferInput(name, list(arr.shape), overhead.V2_TYPES[arr.dtype])
        t.set_data_from_numpy(arr, binary_data=True)
        inputs.append(t)
    outputs = [triton_http.InferRequestedOutput(n, binary_data=True) for n in ("logits", "probabilities")]
    body, header_length = triton_http.InferenceServerClient.generate_request_body(inputs, outputs=outputs)
    ours = overhead.v2_binary_body(tensors, ["logits", "probabilities"])
    assert ours.content == body and ours.headers["inference-header-content-length"] == str(header_length)


def test_every_path_carries_the_same_scene(overhead, live_server, tiny_model_dir, info):
    tensors = overhead.scene_inputs(info)
    candidates = np.zeros((1, 0, info["num_waypoints"], 2), np.float32)
    engine = overhead.Bare(tiny_model_dir, "planner", 1, {**tensors, "candidates": candidates})
    bodies = {
        overhead.PLAN_JSON: overhead.plan_body(info, tensors, binary=False),
        overhead.PLAN_SAFETENSORS: overhead.plan_body(info, tensors, binary=True),
        overhead.V2_BINARY: overhead.v2_binary_body(tensors, ["logits", "probabilities"]),
        overhead.GRPC: overhead.grpc_infer_request(info["name"], tensors),
    }
    # The JSON body carries what the tensors hold, mask and ego state included.
    sent = json.loads(bodies[overhead.PLAN_JSON].content)
    assert set(sent["scene"][info["scene_groups"][0]["name"]]) == {"tokens", "mask"}
    assert sent["ego_state"][info["ego_state_fields"][0]] == 22.0
    tops = overhead.top_choices(
        live_server.url, f"/v2/models/{info['name']}/infer", live_server.grpc_url, bodies, engine
    )
    assert set(tops) == {overhead.BARE, *bodies} and len(set(tops.values())) == 1


def test_a_served_load_accounts_for_the_server_time(overhead, live_server, info):
    tensors = overhead.scene_inputs(info)
    request = overhead.grpc_infer_request(info["name"], tensors)
    run = overhead.run_closed_grpc

    def grpc(duration: float):
        return asyncio.run(run(live_server.grpc_url, [request], 1, duration, 5, 10.0))

    grpc_load = overhead.Load(grpc, live_server.url)
    results, _ = grpc_load(10.0)
    assert [kind for _, kind, _ in results] == ["ok"] * 5
    account = grpc_load.account()
    assert account["client_mean_ms"] > 0 and account["server_request_mean_ms"] > 0
    assert account["planner_mean_ms"] > 0
    assert account["overhead_mean_ms"] == pytest.approx(
        account["client_mean_ms"] - account["planner_mean_ms"]
    )
    bare = overhead.Load(lambda d: ([(0.002, "ok", None), (0.004, "ok", None)], 0.006))
    bare(1.0)
    assert bare.account() == {"client_mean_ms": pytest.approx(3.0)}
