"""OIP v2 over gRPC: tritonclient.grpc, unchanged, against a real vadv2-serve on loopback."""

import signal
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import grpc
import httpx
import numpy as np
import pytest
import tritonclient.grpc as triton
from tritonclient.grpc import service_pb2 as pb
from tritonclient.grpc import service_pb2_grpc
from tritonclient.utils import InferenceServerException

from tests.conftest import LiveServer
from tests.service.test_v2 import V2_TYPES, v2_inputs

ROUTE = "/inference.GRPCInferenceService/ModelInfer"


def triton_inputs(arrays: dict) -> list:
    inputs = []
    for name, arr in arrays.items():
        t = triton.InferInput(name, list(arr.shape), V2_TYPES[arr.dtype])
        t.set_data_from_numpy(arr)
        inputs.append(t)
    return inputs


def failure(call) -> InferenceServerException:
    with pytest.raises(InferenceServerException) as exc:
        call()
    return exc.value


@pytest.fixture(scope="module")
def client(live_server):
    with triton.InferenceServerClient(live_server.grpc_url) as c:
        yield c


def test_health_and_metadata_match_http(live_server, client):
    assert client.is_server_live() and client.is_server_ready() and client.is_model_ready("vadv2")
    assert client.get_server_metadata(as_json=True)["name"] == "vadv2-serve"
    grpc_meta = client.get_model_metadata("vadv2", as_json=True)
    http_meta = httpx.get(live_server.url + "/v2/models/vadv2").json()
    assert grpc_meta["platform"] == http_meta["platform"] == "onnxruntime_onnx"
    assert grpc_meta["versions"] == http_meta["versions"]
    for g, h in zip(
        grpc_meta["inputs"] + grpc_meta["outputs"], http_meta["inputs"] + http_meta["outputs"], strict=True
    ):
        assert (g["name"], g["datatype"], [int(d) for d in g["shape"]]) == (
            h["name"],
            h["datatype"],
            h["shape"],
        )
    assert failure(lambda: client.get_model_metadata("other")).status() == "StatusCode.NOT_FOUND"
    assert failure(lambda: client.is_model_ready("vadv2", "99")).status() == "StatusCode.NOT_FOUND"


def test_grpc_plans_as_http_v2_does(live_server, client, info):
    arrays = v2_inputs(info, b=3, seed=4)
    result = client.infer("vadv2", triton_inputs(arrays), request_id="g1")
    assert result.get_response().id == "g1" and result.get_response().model_version == info["version"]
    http = triton_http_probabilities(live_server, arrays)
    probs = result.as_numpy("probabilities")
    assert probs.shape == (3, 64) and np.allclose(probs.sum(-1), 1, atol=1e-4)
    np.testing.assert_allclose(probs, http, atol=1e-6)
    only = client.infer("vadv2", triton_inputs(arrays), outputs=[triton.InferRequestedOutput("logits")])
    assert [o.name for o in only.get_response().outputs] == ["logits"]
    # Typed contents (no raw_input_contents), as KServe's own clients may send them.
    req = pb.ModelInferRequest(model_name="vadv2", id="typed")
    for name, arr in arrays.items():
        t = req.inputs.add(name=name, datatype=V2_TYPES[arr.dtype], shape=arr.shape)
        field = t.contents.bool_contents if arr.dtype == bool else t.contents.fp32_contents
        field.extend(arr.ravel().tolist())
    with grpc.insecure_channel(live_server.grpc_url) as channel:
        resp = service_pb2_grpc.GRPCInferenceServiceStub(channel).ModelInfer(req)
    index = [o.name for o in resp.outputs].index("probabilities")
    typed = np.frombuffer(resp.raw_output_contents[index], "<f4").reshape(3, 64)
    np.testing.assert_allclose(typed, probs, atol=1e-6)
    text = httpx.get(live_server.url + "/metrics").text
    assert (
        f'vadv2_request_duration_seconds_count{{model_version="{info["version"]}",route="{ROUTE}",status_class="2xx"}}'
        in text
    )


def triton_http_probabilities(live_server, arrays: dict) -> np.ndarray:
    import tritonclient.http as triton_http

    with triton_http.InferenceServerClient(live_server.url.removeprefix("http://")) as c:
        inputs = []
        for name, arr in arrays.items():
            t = triton_http.InferInput(name, list(arr.shape), V2_TYPES[arr.dtype])
            t.set_data_from_numpy(arr, binary_data=True)
            inputs.append(t)
        return c.infer("vadv2", inputs).as_numpy("probabilities")


def test_bad_input_is_invalid_argument_naming_it(live_server, client, info):
    arrays = v2_inputs(info, b=1)
    arrays["ego_state"][0, 0] = np.nan
    exc = failure(lambda: client.infer("vadv2", triton_inputs(arrays)))
    assert exc.status() == "StatusCode.INVALID_ARGUMENT" and exc.message().startswith("ego_state")
    arrays = v2_inputs(info, b=1)
    arrays["navi"] = arrays["navi"].astype(np.float64)
    inputs = triton_inputs({k: v for k, v in arrays.items() if k != "navi"})
    navi = triton.InferInput("navi", list(arrays["navi"].shape), "INT8")
    navi.set_data_from_numpy(arrays["navi"].astype(np.int8))
    exc = failure(lambda: client.infer("vadv2", [*inputs, navi]))
    assert (
        exc.status() == "StatusCode.INVALID_ARGUMENT" and "navi" in exc.message() and "INT8" in exc.message()
    )
    missing = triton_inputs({k: v for k, v in v2_inputs(info, b=1).items() if k != "ego_state"})
    exc = failure(lambda: client.infer("vadv2", missing))
    assert exc.status() == "StatusCode.INVALID_ARGUMENT" and "ego_state" in exc.message()
    exc = failure(lambda: client.infer("other", triton_inputs(v2_inputs(info, b=1))))
    assert exc.status() == "StatusCode.NOT_FOUND" and "other" in exc.message()
    exc = failure(
        lambda: client.infer(
            "vadv2", triton_inputs(v2_inputs(info, b=1)), outputs=[triton.InferRequestedOutput("plans")]
        )
    )
    assert exc.status() == "StatusCode.INVALID_ARGUMENT" and exc.message().startswith("outputs")
    # The gRPC layer's own limit: a message over max_body_bytes (16 MiB) is never read whole.
    big = v2_inputs(info, b=1)
    big["candidates"] = np.zeros((1, 400_000, 6, 2), np.float32)  # 19 MB
    exc = failure(lambda: client.infer("vadv2", triton_inputs(big)))
    assert exc.status() == "StatusCode.RESOURCE_EXHAUSTED"
    assert client.infer("vadv2", triton_inputs(v2_inputs(info, b=1))).as_numpy("probabilities").shape == (
        1,
        64,
    )


def test_overload_is_resource_exhausted_with_retry_after_and_deadlines_exceeded(tiny_model_dir):
    server = LiveServer(tiny_model_dir, max_queue_size=1, max_batch_size=1)
    try:
        info = httpx.get(server.url + "/model").json()
        arrays = v2_inputs(info, b=1)
        arrays["candidates"] = np.zeros((1, 200, 6, 2), np.float32)  # slower requests keep the queue full
        req = pb.ModelInferRequest(model_name="vadv2")
        for name, arr in arrays.items():
            req.inputs.add(name=name, datatype=V2_TYPES[arr.dtype], shape=arr.shape)
            req.raw_input_contents.append(arr.tobytes())
        with grpc.insecure_channel(server.grpc_url) as channel:
            infer = service_pb2_grpc.GRPCInferenceServiceStub(channel).ModelInfer

            def call(_):
                try:
                    infer(req)
                    return grpc.StatusCode.OK, ()
                except grpc.RpcError as exc:
                    return exc.code(), exc.trailing_metadata()

            with ThreadPoolExecutor(16) as pool:
                results = list(pool.map(call, range(48)))
            codes = {code for code, _ in results}
            assert grpc.StatusCode.OK in codes and grpc.StatusCode.RESOURCE_EXHAUSTED in codes
            assert codes <= {grpc.StatusCode.OK, grpc.StatusCode.RESOURCE_EXHAUSTED}
            trailing = dict(next(m for c, m in results if c == grpc.StatusCode.RESOURCE_EXHAUSTED))
            assert int(trailing["retry-after"]) >= 1 and trailing["vadv2-error-type"] == "overloaded"
            # 0.1 ms is shorter than any round trip through the server (a thread hop to
            # onnxruntime and back alone takes longer); 1 ms was met on a fast CPU.
            with pytest.raises(grpc.RpcError) as exc:
                infer(req, timeout=1e-4)
            assert exc.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
            assert infer(req).model_name == "vadv2"
    finally:
        log = server.stop()
    assert "Traceback" not in log


def test_sigterm_drains_calls_in_flight_and_refuses_new_ones(tiny_model_dir):
    server = LiveServer(tiny_model_dir, max_batch_size=1, max_candidates=4096, max_decode_queue=16)
    info = httpx.get(server.url + "/model").json()
    arrays = v2_inputs(info, b=6)  # 10 calls of 6 rows: within the queue's 64, run one row at a time
    arrays["candidates"] = np.zeros((6, 2048, 6, 2), np.float32)  # slow rows keep calls in flight
    inputs = triton_inputs(arrays)
    done, errors = [], []
    first = threading.Event()

    def call():
        with triton.InferenceServerClient(server.grpc_url) as c:
            try:
                c.infer("vadv2", inputs, client_timeout=120)  # the call's deadline is the request's
                done.append(time.monotonic())
                first.set()
            except InferenceServerException as exc:
                errors.append(exc)

    threads = [threading.Thread(target=call) for _ in range(10)]
    for t in threads:
        t.start()
    assert first.wait(120)
    stopped = time.monotonic()
    server.proc.send_signal(signal.SIGTERM)  # while the other calls' rows wait in the queue
    refused = None
    with triton.InferenceServerClient(server.grpc_url) as c:
        while refused is None and len(done) + len(errors) < 10:
            try:
                c.is_server_live(client_timeout=5)
                time.sleep(0.01)
            except InferenceServerException as exc:
                # A probe that reached the server just as it stopped is cancelled, not refused:
                # the next one comes during the drain.
                if exc.status() != "StatusCode.CANCELLED":
                    refused = exc.status()
    for t in threads:
        t.join(120)
    assert server.proc.wait(30) == 0
    server.log.close()
    assert not errors, [e.message() for e in errors]
    assert len(done) == 10 and max(done) > stopped  # in flight at SIGTERM, and answered
    assert refused == "StatusCode.UNAVAILABLE"  # a call that came during the drain


def test_grpc_can_be_turned_off(tiny_model_dir):
    server = LiveServer(tiny_model_dir, allow_grpc="false")
    try:
        with triton.InferenceServerClient(server.grpc_url) as c:
            assert failure(lambda: c.is_server_live(client_timeout=2)).status() in (
                "StatusCode.UNAVAILABLE",
                "StatusCode.DEADLINE_EXCEEDED",
            )
    finally:
        server.stop()
