"""schemathesis over the live OpenAPI document of a real server: no 5xx, every response
as documented, and a request valid against the document is planned from (positive data
acceptance). VADV2_FUZZ_EXAMPLES raises the per-operation example count for a longer run.

JSON Schema cannot state a few cross-field rules the server checks (a mask as long as its tokens,
a base64 buffer as long as its shape, an image that decodes); `consistent` rewrites generated
bodies to honour them, keeping every other generated value."""

import base64
import io
import os

import numpy as np
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.specs.openapi.checks import negative_data_rejection, positive_data_acceptance

EXAMPLES = int(os.environ.get("VADV2_FUZZ_EXAMPLES", "12"))


def _png(shape) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.zeros(shape, np.uint8)).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def consistent(body: dict, info: dict) -> None:
    """Rewrites what JSON Schema cannot express, in place: a b64 tensor becomes the nested-list
    tensor the field needs (zeros), masks follow their tokens, encoded frames become real PNGs,
    and deadline_ms goes (a tiny generated deadline is rightly a 504)."""
    d = info["scene_groups"][0]["d_model"]
    total = sum(g["default_size"] for g in info["scene_groups"])
    shape = info["image_shape"]
    body.pop("deadline_ms", None)
    for group in (body.get("scene") or {}).values():
        if isinstance(group.get("tokens"), dict):
            group["tokens"] = [[0.0] * d]
        if isinstance(group.get("mask"), list | dict):
            group["mask"] = [True] * len(group["tokens"])
    if isinstance(body.get("scene_tokens"), dict):
        body["scene_tokens"] = [[0.0] * d] * total
    if isinstance(body.get("scene_mask"), dict):
        body["scene_mask"] = [True] * total
    for name in ("candidates", "previous_plan"):
        if isinstance(body.get(name), dict):
            body.pop(name)
    images = body.get("images")
    if isinstance(images, dict):
        body["images"] = np.zeros(shape, int).tolist()
    elif isinstance(images, list) and images and isinstance(images[0], str):
        body["images"] = [_png(shape[1:])] * shape[0]


def test_live_openapi(live_server):
    import httpx

    info = httpx.get(live_server.url + "/model").json()
    api = schemathesis.openapi.from_url(live_server.url + "/openapi.json")
    operations = [result.ok() for result in api.get_all_operations()]
    assert len(operations) >= 8
    calls = []

    for operation in operations:

        @given(case=operation.as_strategy())
        @settings(
            max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), database=None
        )
        def run(case):
            checks_off = [negative_data_rejection]  # the document describes a subset of what is refused 4xx
            if case.path.endswith("/infer") or case.media_type != "application/json":
                # Per-tensor batch consistency (v2) and binary bodies are beyond JSON Schema: no 5xx
                # and documented responses are still checked there.
                checks_off.append(positive_data_acceptance)
            if case.path == "/plan" and isinstance(case.body, dict):
                consistent(case.body, info)
            # A generous timeout: on 2 shared cores a legal request can queue behind training jobs.
            case.call_and_validate(base_url=live_server.url, excluded_checks=checks_off, timeout=120)
            calls.append(case.path)

        run()
    print(f"schemathesis: {len(calls)} cases over {len(operations)} operations, all checks passed")
