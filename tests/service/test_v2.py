"""The Open Inference Protocol v2 routes (KServe / Triton) of a real vadv2-serve on loopback."""

import json

import httpx
import numpy as np


def v2_inputs(info, b=2, seed=0):
    rng = np.random.default_rng(seed)
    d = info["scene_groups"][0]["d_model"]
    arrays = {}
    for g in info["scene_groups"]:
        arrays[f"{g['name']}_tokens"] = rng.normal(size=(b, g["default_size"], d)).astype(np.float32)
        arrays[f"{g['name']}_mask"] = np.ones((b, g["default_size"]), bool)
    arrays["navi"] = np.eye(len(info["navi_classes"]), dtype=np.float32)[[0] * b]
    arrays["ego_state"] = np.tile(np.array([22.0, 0.1, 0.0, 0.0, 0.0], np.float32), (b, 1))
    return arrays


V2_TYPES = {np.dtype("float32"): "FP32", np.dtype("bool"): "BOOL"}


def test_open_inference_protocol_v2_json_and_binary(live_server, info):
    base = live_server.url + "/v2"
    assert (
        httpx.get(base + "/health/live").status_code == 200
        and httpx.get(base + "/health/ready").status_code == 200
    )
    meta = httpx.get(base + "/models/vadv2").json()
    assert meta["platform"] == "onnxruntime_onnx" and {"navi", "ego_state", "agent_tokens"} <= {
        i["name"] for i in meta["inputs"]
    }
    assert httpx.get(base + "/models/other").status_code == 404
    arrays = v2_inputs(info)
    req = {
        "id": "r1",
        "inputs": [
            {"name": k, "shape": list(v.shape), "datatype": V2_TYPES[v.dtype], "data": v.ravel().tolist()}
            for k, v in arrays.items()
        ],
        "outputs": [{"name": "probabilities"}],
    }
    r = httpx.post(base + "/models/vadv2/infer", json=req)
    assert r.status_code == 200, r.text
    out = r.json()["outputs"][0]
    probs_json = np.asarray(out["data"], np.float32).reshape(out["shape"])
    assert probs_json.shape == (2, 64) and np.allclose(probs_json.sum(-1), 1, atol=1e-4)
    # The binary tensor extension, as tritonclient sends it.
    header = {
        "inputs": [
            {
                "name": k,
                "shape": list(v.shape),
                "datatype": V2_TYPES[v.dtype],
                "parameters": {"binary_data_size": v.nbytes},
            }
            for k, v in arrays.items()
        ],
        "outputs": [{"name": "probabilities", "parameters": {"binary_data": True}}],
    }
    head = json.dumps(header).encode()
    body = head + b"".join(v.tobytes() for v in arrays.values())
    r = httpx.post(
        base + "/models/vadv2/infer",
        content=body,
        headers={
            "Inference-Header-Content-Length": str(len(head)),
            "content-type": "application/octet-stream",
        },
    )
    assert r.status_code == 200, r.text
    n = int(r.headers["inference-header-content-length"])
    meta = json.loads(r.content[:n])
    probs_bin = np.frombuffer(r.content[n:], "<f4").reshape(meta["outputs"][0]["shape"])
    np.testing.assert_allclose(probs_bin, probs_json, rtol=1e-5)
    bad = {"inputs": [{"name": "navi", "shape": [1, 6], "datatype": "FP32", "data": [1, 0, 0, 0, 0, 0]}]}
    r = httpx.post(base + "/models/vadv2/infer", json=bad)
    assert r.status_code == 422 and "missing" in r.json()["error"]


def test_tritonclient_works_unchanged(live_server, info):
    import tritonclient.http as triton

    client = triton.InferenceServerClient(url=live_server.url.removeprefix("http://"))
    assert client.is_server_live() and client.is_server_ready() and client.is_model_ready("vadv2")
    assert client.get_model_metadata("vadv2")["name"] == "vadv2"
    server = client.get_server_metadata()
    assert server["name"] == "vadv2-serve" and "binary_tensor_data" in server["extensions"]
    arrays = v2_inputs(info, b=3, seed=2)
    inputs = []
    for k, v in arrays.items():
        t = triton.InferInput(k, list(v.shape), V2_TYPES[v.dtype])
        t.set_data_from_numpy(v, binary_data=True)
        inputs.append(t)
    result = client.infer(
        "vadv2",
        inputs,
        outputs=[
            triton.InferRequestedOutput("probabilities", binary_data=True),
            triton.InferRequestedOutput("logits", binary_data=False),
        ],
    )
    probs, logits = result.as_numpy("probabilities"), result.as_numpy("logits")
    assert probs.shape == (3, 64) and logits.shape == (3, 64)
    np.testing.assert_allclose(
        probs, np.exp(logits) / np.exp(logits).sum(-1, keepdims=True), rtol=1e-4, atol=1e-6
    )


def v2_json(info, **extra) -> dict:
    inputs = [
        {"name": k, "shape": list(v.shape), "datatype": V2_TYPES[v.dtype], "data": v.ravel().tolist()}
        for k, v in v2_inputs(info, b=1).items()
    ]
    return {"inputs": inputs, **extra}


def test_openapi_declares_the_requested_outputs_and_the_server_refuses_others(live_server, info):
    spec = httpx.get(live_server.url + "/openapi.json").json()
    schemas = spec["components"]["schemas"]
    names = schemas["V2RequestedOutput"]["properties"]["name"]["enum"]
    assert names == ["logits", "probabilities", "candidate_logits", "candidate_probabilities"]
    assert schemas["V2OutputParameters"]["properties"]["binary_data"]["type"] == "boolean"
    url = live_server.url + "/v2/models/vadv2/infer"
    for outputs, field in (
        ([{"name": ""}], "outputs.0.name"),
        (
            [{"name": "probabilities", "parameters": {"binary_data": "true"}}],
            "outputs.0.parameters.binary_data",
        ),
    ):
        r = httpx.post(url, json=v2_json(info, outputs=outputs))
        assert r.status_code == 422 and r.json()["field"] == field, r.text
    # Other parameters are the protocol's extensions, accepted as Triton accepts them.
    ok = v2_json(
        info, outputs=[{"name": "logits", "parameters": {"binary_data": False, "classification": 0}}]
    )
    assert httpx.post(url, json=ok).status_code == 200


def test_openapi_declares_the_binary_extension_and_the_server_follows_it(live_server, info):
    spec = httpx.get(live_server.url + "/openapi.json").json()
    infer = spec["paths"]["/v2/models/{name}/infer"]["post"]
    params = {p["name"]: p for p in infer["parameters"]}
    header = params["Inference-Header-Content-Length"]
    assert header["in"] == "header" and header["schema"] == {"type": "integer", "minimum": 0}
    assert params["name"]["schema"]["enum"] == [info["name"]]
    ok = infer["responses"]["200"]
    assert {"application/json", "application/octet-stream"} <= set(ok["content"])
    assert "Inference-Header-Content-Length" in ok["headers"]
    # Raw tensors without the header that says where the JSON ends: refused naming the header.
    arrays = v2_inputs(info, b=1)
    r = httpx.post(
        live_server.url + "/v2/models/vadv2/infer",
        content=b"".join(v.tobytes() for v in arrays.values()),
        headers={"content-type": "application/octet-stream"},
    )
    assert r.status_code == 400 and r.json()["field"] == "Inference-Header-Content-Length", r.text
