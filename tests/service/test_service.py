"""A real vadv2-serve process on loopback serving the real exported tiny model."""

import base64
import io
import json
import re
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
from vadv2_client.codec import to_base64, write_safetensors

from tests.conftest import LiveServer


def scene_request(info, seed=0, **extra):
    rng = np.random.default_rng(seed)
    d = info["scene_groups"][0]["d_model"]
    scene = {
        g["name"]: {"tokens": rng.normal(size=(g["default_size"], d)).round(4).tolist()}
        for g in info["scene_groups"]
    }
    ego = dict(zip(info["ego_state_fields"], [22.0, 0.1, 0.0, 0.0, 0.0], strict=True))
    return {"scene": scene, "navi": "follow_lane", "ego_state": ego, **extra}


def images_array(info, seed=0):
    return np.random.default_rng(seed).integers(0, 256, info["image_shape"], dtype=np.uint8)


def post(server, body, **kw):
    return httpx.post(server.url + "/plan", json=body, timeout=30, **kw)


def test_health_ready_and_model(live_server, info):
    assert httpx.get(live_server.url + "/healthz").json() == {"status": "alive"}
    assert httpx.get(live_server.url + "/readyz").status_code == 200
    assert info["vocabulary_size"] == 64 and info["navi_classes"][0] == "follow_lane"
    assert "vocabulary" not in info
    full = httpx.get(live_server.url + "/model", params={"vocabulary": "true"}).json()
    assert np.asarray(full["vocabulary"]).shape == (64, info["num_waypoints"], 2)


def test_plan_from_encoded_scene(live_server, info):
    r = post(live_server, scene_request(info, top_k=3, request_id="abc"))
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["request_id"] == "abc" and len(body["trajectories"]) == 3
    probs = [t["probability"] for t in body["trajectories"]]
    assert probs == sorted(probs, reverse=True) and body["confidence"]["top1"] == probs[0]
    assert body["confidence"]["margin"] == pytest.approx(probs[0] - probs[1])
    assert 0 <= body["confidence"]["normalized_entropy"] <= 1
    assert "conflict" not in body["confidence"]  # scene tokens: no perception to check against
    wp = body["trajectories"][0]["waypoints"]
    assert [w["t"] for w in wp] == [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
    assert body["decision"]["use"] in ("learned", "fallback") and body["model"]["checksum"]
    assert body["timings"]["total_ms"] > 0 and body["timings"]["encoder_ms"] == 0


def test_json_lists_base64_and_safetensors_agree(live_server, info):
    req = scene_request(info, seed=3, return_distribution=True)
    ref = post(live_server, req).json()
    b64 = json.loads(json.dumps(req))
    for g in b64["scene"].values():
        g["tokens"] = to_base64(np.asarray(g["tokens"], np.float32))
    via_b64 = post(live_server, b64).json()
    tensors = {f"{g}_tokens": np.asarray(v["tokens"], np.float32) for g, v in req["scene"].items()}
    tensors["ego_state"] = np.asarray(list(req["ego_state"].values()), np.float32)
    body = write_safetensors(tensors, {"navi": "follow_lane", "return_distribution": "true"})
    via_bin = httpx.post(
        live_server.url + "/plan", content=body, headers={"content-type": "application/x-safetensors"}
    ).json()
    for other in (via_b64, via_bin):
        assert [t["index"] for t in other["trajectories"]] == [t["index"] for t in ref["trajectories"]]
        np.testing.assert_allclose(other["distribution"], ref["distribution"], rtol=1e-5, atol=1e-7)


def test_padding_tokens_change_nothing(live_server, info):
    req = scene_request(info, seed=4, return_distribution=True)
    ref = post(live_server, req).json()["distribution"]
    padded = json.loads(json.dumps(req))
    agent = padded["scene"]["agent"]
    n = len(agent["tokens"])
    agent["tokens"] = agent["tokens"] + [[99.0] * len(agent["tokens"][0])] * 3
    agent["mask"] = [True] * n + [False] * 3
    np.testing.assert_allclose(post(live_server, padded).json()["distribution"], ref, rtol=1e-5, atol=1e-7)


def test_plan_from_images_array_and_png(live_server, info):
    from PIL import Image

    frames = images_array(info, seed=5)
    r1 = post(live_server, {"images": to_base64(frames), "navi": 0, "ego_state": [20, 0, 0, 0, 0]})
    assert r1.status_code == 200, r1.text
    pngs = []
    for f in frames:
        buf = io.BytesIO()
        Image.fromarray(f).save(buf, format="PNG")
        pngs.append(base64.b64encode(buf.getvalue()).decode())
    r2 = post(live_server, {"images": pngs, "navi": 0, "ego_state": [20, 0, 0, 0, 0]})
    assert r2.status_code == 200, r2.text
    assert r1.json()["trajectories"][0]["index"] == r2.json()["trajectories"][0]["index"]
    assert r2.json()["timings"]["encoder_ms"] > 0


def test_rule_filter_ranks_only_trajectories_clear_of_the_predicted_scene(live_server, info, tiny_model_dir):
    import onnxruntime as ort

    from vadv2.contract.conflict import MAP_AHEAD, perceived_conflicts

    frames = images_array(info, seed=8)
    body = {
        "images": to_base64(frames),
        "navi": 0,
        "ego_state": [20, 0, 0, 0, 0],
        "top_k": 8,
        "return_distribution": True,
    }
    plain = post(live_server, body).json()
    filtered = post(live_server, {**body, "rule_filter": True}).json()
    assert "rule_filter" not in plain
    # The check the server ran, redone here from the exported encoder's own predictions.
    encoder = ort.InferenceSession(str(tiny_model_dir / "encoder.onnx"), providers=["CPUExecutionProvider"])
    names = [o.name for o in encoder.get_outputs()]
    out = dict(zip(names, encoder.run(None, {"images": frames[None]}), strict=True))
    perception = {k: v[0] for k, v in out.items() if k.startswith(("agent_", "map_"))}
    vocab = np.load(tiny_model_dir / "vocabulary.npy")
    conflict = perceived_conflicts(vocab, perception, reach=MAP_AHEAD)
    report = filtered["rule_filter"]
    assert report == {
        "dropped": int(conflict.sum()),
        "kept": int((~conflict).sum()),
        "all_conflicting": False,
    }
    probs = np.asarray(plain["distribution"])
    expected = [i for i in np.argsort(-probs, kind="stable") if not conflict[i]][:8]
    assert [t["index"] for t in filtered["trajectories"]] == expected
    assert filtered["confidence"] == plain["confidence"]
    # The conflict signal, with or without the filter: the same check on the most probable entries.
    likely = np.argsort(-probs, kind="stable")[:256]
    mass = plain["confidence"]["conflict"]
    assert mass == pytest.approx(float(probs[likely][conflict[likely]].sum()), abs=1e-6)
    # The tiny export names no rule, so it has the old global one; GET /model says which rule applies.
    assert info["switching"] == {"confidence_threshold": 0.2, "conflict_threshold": 1.0}
    assert info["post_solver"] == {"refine_tolerance": 0.0}  # and no post-solver unless asked
    assert plain["decision"]["conflict_threshold"] == 1.0 and plain["decision"]["threshold"] == 0.2
    asked = post(live_server, {**body, "conflict_threshold": 0.25}).json()
    assert asked["decision"]["conflict_threshold"] == 0.25 and asked["confidence"] == plain["confidence"]


def test_candidates_are_scored_beside_the_vocabulary(live_server, info):
    vocab = np.asarray(
        httpx.get(live_server.url + "/model", params={"vocabulary": "true"}).json()["vocabulary"]
    )
    req = scene_request(info, seed=6, top_k=5, return_distribution=True)
    base = post(live_server, req).json()
    best = base["trajectories"][0]["index"]
    req["candidates"] = vocab[[best]].tolist()
    body = post(live_server, req).json()
    cands = [t for t in body["trajectories"] if t["source"] == "candidate"]
    assert len(cands) == 1 and cands[0]["index"] == 0
    # A copy of the best vocabulary entry scores the same as it.
    assert cands[0]["probability"] == pytest.approx(body["distribution"][best], rel=1e-4)


@pytest.mark.parametrize(
    "change, field",
    [
        ({"navi": "fly"}, "navi"),
        ({"navi": 17}, "navi"),
        ({"ego_state": {"speed": 1.0}}, "ego_state"),
        ({"ego_state": [1.0, 2.0]}, "ego_state"),
        ({"top_k": 0}, "top_k"),
        ({"top_k": 100000}, "top_k"),
        ({"confidence_threshold": 0.99}, "confidence_threshold"),
        ({"unexpected": 1}, "unexpected"),
        ({"candidates": [[[0.0, 0.0]]]}, "candidates"),
        ({"rule_filter": True}, "rule_filter"),
        ({"conflict_threshold": 0.5}, "conflict_threshold"),
    ],
)
def test_bad_fields_get_422_naming_the_field(live_server, info, change, field):
    r = post(live_server, {**scene_request(info), **change})
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["type"] == "validation_error" and field in (err["field"] or "") and err["message"]


def test_bad_tensors_are_refused(live_server, info):
    req = scene_request(info)
    req["scene"]["map"]["tokens"][0][0] = float("nan")
    r = httpx.post(
        live_server.url + "/plan",
        content=json.dumps(req).replace("NaN", "NaN"),
        headers={"content-type": "application/json"},
    )
    assert r.status_code == 422 and "NaN" in r.json()["error"]["message"]
    req = scene_request(info)
    req["scene"]["map"]["tokens"] = [[1.0, 2.0]]
    r = post(live_server, req)
    assert r.status_code == 422 and r.json()["error"]["field"] == "scene.map.tokens"
    req = scene_request(info)
    del req["scene"]["agent"]
    assert post(live_server, req).status_code == 422
    r = post(
        live_server,
        {"images": ["bm90IGFuIGltYWdl"] * info["image_shape"][0], "navi": 0, "ego_state": [1, 0, 0, 0, 0]},
    )
    assert r.status_code == 422 and "corrupt" in r.json()["error"]["message"]
    r = post(
        live_server,
        {"images": to_base64(np.zeros((2, 3, 4), np.uint8)), "navi": 0, "ego_state": [1, 0, 0, 0, 0]},
    )
    assert r.status_code == 422 and r.json()["error"]["field"] == "images"
    r = httpx.post(
        live_server.url + "/plan",
        content=b"\x05\x00\x00\x00\x00\x00\x00\x00{bad}",
        headers={"content-type": "application/x-safetensors"},
    )
    assert r.status_code == 422
    r = httpx.post(
        live_server.url + "/plan", content=b"{not json", headers={"content-type": "application/json"}
    )
    assert r.status_code == 400 and r.json()["error"]["type"] == "bad_request"
    r = httpx.post(live_server.url + "/plan", content=b"x", headers={"content-type": "text/plain"})
    assert r.status_code == 415
    # The server is unharmed: a good request still plans.
    assert post(live_server, scene_request(info)).status_code == 200


def test_concurrent_requests_are_batched_and_metrics_move(live_server, info):
    reqs = [scene_request(info, seed=s) for s in range(24)]
    with ThreadPoolExecutor(12) as pool:
        responses = list(pool.map(lambda r: post(live_server, r), reqs))
    assert all(r.status_code == 200 for r in responses)
    assert max(r.json()["timings"]["batch_size"] for r in responses) > 1
    # Batched answers equal unbatched ones.
    alone = post(live_server, reqs[7]).json()
    assert [t["index"] for t in alone["trajectories"]] == [
        t["index"] for t in responses[7].json()["trajectories"]
    ]
    text = httpx.get(live_server.url + "/metrics").text
    version = info["version"]
    # Prometheus writes label names in order.
    assert (
        f'vadv2_request_duration_seconds_count{{model_version="{version}",route="/plan",status_class="2xx"}}'
        in text
    )
    assert (
        "vadv2_batch_size_bucket" in text
        and f'vadv2_inference_duration_seconds_count{{model_version="{version}",stage="planner"}}' in text
    )
    assert (
        "vadv2_decisions_total{decision=" in text
        and 'route="/metrics"' not in text
        and 'route="/healthz"' not in text
    )


def test_openapi_documents_plan_and_errors(live_server):
    spec = httpx.get(live_server.url + "/openapi.json").json()
    plan = spec["paths"]["/plan"]["post"]
    assert {"422", "429", "504"} <= set(plan["responses"])
    assert "application/x-safetensors" in plan["requestBody"]["content"]
    # Every reference resolves.
    refs = set(re.findall(r'"#/components/schemas/([^"]+)"', json.dumps(spec)))
    schemas = spec["components"]["schemas"]
    assert {
        "PlanBody",
        "ScenePlanRequest",
        "ImagePlanRequest",
        "SceneGroupInput",
        "B64Tensor",
        "V2InferRequest",
    } <= refs
    assert refs <= set(schemas)
    # The two input forms are exclusive, and the served model's dimensions are in the document.
    assert len(schemas["PlanBody"]["oneOf"]) == 2
    info = httpx.get(live_server.url + "/model").json()
    scene = schemas["ScenePlanRequest"]["properties"]["scene"]["anyOf"][0]
    assert scene["required"] == [g["name"] for g in info["scene_groups"]]
    row = schemas["SceneGroupInput"]["properties"]["tokens"]["anyOf"][0]["items"]
    assert row["minItems"] == row["maxItems"] == info["scene_groups"][0]["d_model"]


def document_accepts(spec: dict, component: str, value) -> bool:
    """Whether `value` is valid against the served document's `component` schema."""
    import jsonschema

    root = {"$ref": f"#/components/schemas/{component}", "components": spec["components"]}
    return jsonschema.Draft202012Validator(root).is_valid(value)


def test_openapi_and_server_agree_on_the_scene_forms(live_server, info):
    spec = httpx.get(live_server.url + "/openapi.json").json()
    req = scene_request(info)
    d = info["scene_groups"][0]["d_model"]
    flat = np.zeros((sum(g["default_size"] for g in info["scene_groups"]), d)).tolist()
    # null is absent, as for every optional field: both say so.
    for nulls in ({"scene_tokens": None}, {"scene_mask": None}, {"scene_tokens": None, "scene_mask": None}):
        assert document_accepts(spec, "PlanBody", {**req, **nulls}), nulls
        assert post(live_server, {**req, **nulls}).status_code == 200, nulls
    ungrouped = {**req, "scene": None, "scene_tokens": flat}
    assert document_accepts(spec, "PlanBody", ungrouped)
    assert post(live_server, ungrouped).status_code == 200
    # Both forms at once: refused by both, the server naming the field.
    both = {**req, "scene_tokens": flat}
    assert not document_accepts(spec, "PlanBody", both)
    r = post(live_server, both)
    assert r.status_code == 422 and r.json()["error"]["field"] == "scene_tokens"
    neither = {**req, "scene": None}
    assert not document_accepts(spec, "PlanBody", neither) and post(live_server, neither).status_code == 422


def test_openapi_and_server_agree_on_encoded_frames(live_server, info):
    from PIL import Image

    spec = httpx.get(live_server.url + "/openapi.json").json()
    history, height, width = info["image_shape"]
    base = {"navi": 0, "ego_state": [1.0, 0, 0, 0, 0]}
    empty = {**base, "images": [""] * history}
    assert not document_accepts(spec, "PlanBody", empty)
    r = post(live_server, empty)
    assert r.status_code == 422 and r.json()["error"]["field"] == "images[0]"
    gif = base64.b64encode(b"GIF89a" + bytes(16)).decode()
    assert not document_accepts(spec, "PlanBody", {**base, "images": [gif] * history})
    buf = io.BytesIO()
    Image.fromarray(np.zeros((height, width), np.uint8)).save(buf, format="PNG")
    png = {**base, "images": [base64.b64encode(buf.getvalue()).decode()] * history}
    assert document_accepts(spec, "PlanBody", png) and post(live_server, png).status_code == 200


def test_openapi_bounds_are_json_schema_keywords(live_server):
    spec = httpx.get(live_server.url + "/openapi.json").json()
    # pydantic's own "ge" / "le" are no JSON Schema keywords: a validator ignores them.
    assert not re.search(r'"(ge|le|gt|lt)":', json.dumps(spec))
    shape = spec["components"]["schemas"]["B64Tensor"]["properties"]["shape"]["items"]
    assert shape == {"type": "integer", "minimum": 0}


def test_docs_load_swagger_ui_from_the_service_itself(live_server):
    """/docs works offline: its script and stylesheet are served by the service, not a CDN."""
    page = httpx.get(live_server.url + "/docs")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assets = re.findall(r'<script src="([^"]+)"|<link[^>]*href="([^"]+)"', page.text)
    urls = {u for pair in assets for u in pair if u}
    assert "://" not in page.text and len(urls) == 3, urls  # the script, the stylesheet, the icon
    kinds = {httpx.get(live_server.url + u).headers["content-type"].split(";")[0] for u in urls}
    assert kinds == {"text/javascript", "text/css", "image/png"}
    bundle = httpx.get(live_server.url + next(u for u in urls if u.endswith(".js")))
    assert bundle.status_code == 200 and "SwaggerUIBundle" in bundle.text
    assert "isOAS31" in bundle.text  # Swagger UI 5: renders the OpenAPI 3.1 document FastAPI writes
    # No page that would load its script from a CDN: ReDoc is not served.
    assert httpx.get(live_server.url + "/redoc").status_code == 404


def test_overload_gets_429_with_retry_after_and_deadlines_504(tiny_model_dir):
    server = LiveServer(tiny_model_dir, max_queue_size=1, max_batch_size=1, max_queue_delay_ms=0)
    try:
        info = httpx.get(server.url + "/model").json()
        req = scene_request(
            info, candidates=np.zeros((200, 6, 2)).tolist()
        )  # slower requests keep the queue full
        with ThreadPoolExecutor(16) as pool:
            responses = list(pool.map(lambda _: post(server, req), range(48)))
        codes = [r.status_code for r in responses]
        assert 200 in codes and 429 in codes and set(codes) <= {200, 429}
        refused = next(r for r in responses if r.status_code == 429)
        assert int(refused.headers["retry-after"]) >= 1 and refused.json()["error"]["type"] == "overloaded"
        assert 'vadv2_rejections_total{reason="queue_full"}' in httpx.get(server.url + "/metrics").text
        r = post(server, scene_request(info, deadline_ms=0.001))
        assert r.status_code == 504 and r.json()["error"]["type"] == "deadline_exceeded"
        assert post(server, scene_request(info)).status_code == 200
    finally:
        log = server.stop()
    assert "Traceback" not in log


def test_body_over_the_limit_is_refused_with_413(live_server):
    r = httpx.post(
        live_server.url + "/plan",
        content=b"x" * (16 * 1024 * 1024 + 1),
        headers={"content-type": "application/json"},
    )
    assert r.status_code == 413 and r.json()["error"]["type"] == "payload_too_large"


def test_logs_are_json_lines_with_request_ids(tiny_model_dir):
    server = LiveServer(tiny_model_dir)
    try:
        info = httpx.get(server.url + "/model").json()
        assert post(server, scene_request(info, request_id="trace-me")).status_code == 200
    finally:
        out = server.stop()
    # uvicorn's own lines too: JSON, and no field carries the ANSI colour codes (JSON escapes them
    # as \u001b, so they are looked for in the decoded values).
    lines = [json.loads(line) for line in out.splitlines()]
    assert any(e["logger"] == "uvicorn.error" for e in lines)
    assert "\x1b" not in out and not any("\x1b" in str(v) for e in lines for v in e.values())
    plans = [e for e in lines if e.get("msg") == "plan"]
    assert plans and plans[0]["request_id"] == "trace-me" and plans[0]["decision"] in ("learned", "fallback")
    assert all({"ts", "level", "logger", "msg"} <= set(e) for e in lines)


def test_requests_that_would_miss_their_deadline_are_refused_up_front(tiny_model_dir):
    server = LiveServer(tiny_model_dir, max_queue_size=1000, max_batch_size=1, deadline_ms=40)
    try:
        info = httpx.get(server.url + "/model").json()
        req = scene_request(info, candidates=np.zeros((200, 6, 2)).tolist())
        with ThreadPoolExecutor(16) as pool:
            codes = [r.status_code for r in pool.map(lambda _: post(server, req), range(64))]
        assert 429 in codes and 200 in codes
        assert (
            'vadv2_rejections_total{reason="would_miss_deadline"}' in httpx.get(server.url + "/metrics").text
        )
    finally:
        server.stop()
