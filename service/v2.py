"""Open Inference Protocol v2 (KServe / Triton) for the planner, so tritonclient and KServe
clients work unchanged. Inputs are the planner graph's (scene tokens per group with masks, navi
one-hot, ego_state, optional candidates), outputs its logits and probabilities. Requests run
through the same decode checks and micro-batcher as POST /plan.

Binary tensor extension: the body is the JSON header followed by raw little-endian tensors; the
`Inference-Header-Content-Length` header gives the JSON length, each binary input carries
parameters.binary_data_size, and outputs asked for with parameters.binary_data=true come back
the same way.
"""

from __future__ import annotations

import asyncio
import json
import time

import numpy as np
from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError

from .pipeline import InputError, PlanJob, parse_array, parse_navi, parse_scene_group
from .protocol import Health, V2InferRequest, V2InferResponse, V2ModelMetadata, V2Tensor, V2TensorMeta

V2_DTYPES = {
    "BOOL": "?",
    "UINT8": "u1",
    "INT32": "<i4",
    "INT64": "<i8",
    "FP16": "<f2",
    "FP32": "<f4",
    "FP64": "<f8",
}
V2_NAMES = {np.dtype(v): k for k, v in V2_DTYPES.items()}
HEADER_LENGTH = "inference-header-content-length"


def _shape(spec_shape: list) -> list[int]:
    return [-1 if isinstance(d, str) else int(d) for d in spec_shape]


def build_router(get_state, service_error) -> APIRouter:
    router = APIRouter(prefix="/v2", tags=["open inference protocol v2"])

    def check_model(st, name: str):
        if st.engine is None:
            raise service_error(503, "not_ready", "model is loading", retry_after=1)
        if name != st.engine.info.name:
            raise service_error(
                404, "not_found", f"unknown model {name!r}; this server serves {st.engine.info.name!r}"
            )
        return st.engine.info

    @router.get("/health/live", response_model=Health)
    async def live() -> Health:
        return Health(status="alive")

    @router.get("/health/ready", response_model=Health)
    async def ready(request: Request):
        if not get_state(request).ready:
            raise service_error(503, "not_ready", "model is loading or shutting down", retry_after=1)
        return Health(status="ready")

    @router.get("/models/{name}", response_model=V2ModelMetadata)
    async def metadata(name: str, request: Request) -> V2ModelMetadata:
        info = check_model(get_state(request), name)
        m = info.manifest["planner"]
        meta = [V2TensorMeta(name=s["name"], datatype=V2_NAMES[np.dtype(_np_dtype(s["dtype"]))], shape=_shape(s["shape"]))
                for s in m["inputs"]]  # fmt: skip
        outs = [V2TensorMeta(name=s["name"], datatype="FP32", shape=_shape(s["shape"])) for s in m["outputs"]]
        return V2ModelMetadata(
            name=info.name, versions=[info.version], platform="onnxruntime_onnx", inputs=meta, outputs=outs
        )

    @router.get("/models/{name}/ready", response_model=Health)
    async def model_ready(name: str, request: Request):
        st = get_state(request)
        check_model(st, name)
        if not st.ready:
            raise service_error(503, "not_ready", "model is loading or shutting down", retry_after=1)
        return Health(status="ready")

    @router.post("/models/{name}/infer", response_model=V2InferResponse, openapi_extra={"requestBody": {"required": True, "content": {
        "application/json": {"schema": {"$ref": "#/components/schemas/V2InferRequest"}},
        "application/octet-stream": {"schema": {"type": "string", "format": "binary"},
                                     "description": "binary tensor extension: JSON header (Inference-Header-Content-Length bytes) + raw tensors"}}}})  # fmt: skip
    async def infer(name: str, request: Request):
        arrival = time.monotonic()
        st = get_state(request)
        info = check_model(st, name)
        if not st.ready:
            raise service_error(503, "not_ready", "model is loading or shutting down", retry_after=1)
        body = await request.body()
        if len(body) > st.settings.max_body_bytes:
            raise service_error(
                413, "payload_too_large", f"body exceeds the limit of {st.settings.max_body_bytes} bytes"
            )
        header_len = int(request.headers.get(HEADER_LENGTH, len(body)))
        try:
            req = V2InferRequest.model_validate(json.loads(body[:header_len]))
            tensors = _decode_inputs(req, memoryview(body)[header_len:])
            jobs = _jobs(info, st.settings, tensors, req.id, arrival)
        except (json.JSONDecodeError, UnicodeDecodeError, ValueError) as exc:
            if isinstance(exc, InputError):
                raise service_error(422, "validation_error", str(exc), exc.field) from None
            if isinstance(exc, ValidationError):
                raise service_error(422, "validation_error", str(exc.errors()[0]["msg"]), None) from None
            raise service_error(400, "bad_request", f"malformed v2 request: {exc}") from None
        futures = []
        for job in jobs:
            try:
                futures.append(st.batcher.submit(job))
            except Exception as exc:  # Overloaded: those already queued still run, and are discarded
                st.metrics.rejections.labels("queue_full").inc()
                raise service_error(429, "overloaded", str(exc), retry_after=st.drain_estimate_s()) from None
        try:
            rows = [r for r, _ in await asyncio.gather(*futures)]
        except Exception as exc:
            raise service_error(504, "deadline_exceeded", str(exc)) from None
        outputs = {
            k: np.stack([r[k] for r in rows])
            for k in ("logits", "probabilities", "candidate_logits", "candidate_probabilities")
        }
        wanted = (
            {o.name: (o.parameters or {}).get("binary_data", False) for o in req.outputs}
            if req.outputs
            else {k: False for k in outputs}
        )
        unknown = set(wanted) - set(outputs)
        if unknown:
            raise service_error(
                422,
                "validation_error",
                f"unknown outputs {sorted(unknown)}; choose from {sorted(outputs)}",
                "outputs",
            )
        return _encode(info, req.id, outputs, wanted)

    return router


def _np_dtype(manifest_dtype: str) -> str:
    return {"float32": "<f4", "bool": "?", "uint8": "u1"}[manifest_dtype]


def _decode_inputs(req: V2InferRequest, binary: memoryview) -> dict[str, np.ndarray]:
    out, offset = {}, 0
    for t in req.inputs:
        dtype = V2_DTYPES.get(t.datatype)
        if dtype is None:
            raise InputError(
                t.name, f"datatype {t.datatype!r} not supported; expected one of {sorted(V2_DTYPES)}"
            )
        count = int(np.prod(t.shape)) if t.shape else 1
        size = (t.parameters or {}).get("binary_data_size")
        if size is not None:
            if size != count * np.dtype(dtype).itemsize or offset + size > len(binary):
                raise InputError(
                    t.name,
                    f"binary_data_size {size} does not match shape {t.shape} of {t.datatype} or the body",
                )
            arr = np.frombuffer(binary[offset : offset + size], dtype=dtype).reshape(t.shape)
            offset += size
        else:
            if t.data is None:
                raise InputError(t.name, "needs data or parameters.binary_data_size")
            try:
                arr = np.asarray(t.data, dtype=dtype).reshape(t.shape)
            except (TypeError, ValueError):
                raise InputError(
                    t.name, f"data does not fill shape {t.shape} with {t.datatype} values"
                ) from None
        out[t.name] = arr
    return out


def _jobs(info, settings, tensors: dict[str, np.ndarray], request_id, arrival: float) -> list[PlanJob]:
    needed = [f"{g}_{p}" for g, _ in info.groups for p in ("tokens", "mask")] + ["navi", "ego_state"]
    missing = [n for n in needed if n not in tensors]
    unknown = set(tensors) - set(needed) - {"candidates"}
    if missing or unknown:
        raise InputError(
            "inputs",
            f"expected inputs {needed} (+ optional candidates); missing {missing}, unknown {sorted(unknown)}",
        )
    b = len(tensors["navi"])
    t = info.vocabulary.shape[1]
    cands = tensors.get("candidates", np.zeros((b, 0, t, 2), np.float32))
    for name, arr in tensors.items():
        if arr.ndim == 0 or len(arr) != b:
            raise InputError(name, f"every input needs the same batch size {b} on its first dimension")
    jobs = []
    for i in range(b):
        scene = {
            g: parse_scene_group(info, g, tensors[f"{g}_tokens"][i], tensors[f"{g}_mask"][i])
            for g, _ in info.groups
        }
        c = parse_array("candidates", cands[i], "float32", 3)
        if c.shape[1:] != (t, 2) or len(c) > settings.max_candidates:
            raise InputError("candidates", f"expected (B, K, {t}, 2) with K <= {settings.max_candidates}")
        try:
            ego = info.spec.ego_state(tensors["ego_state"][i])
        except ValueError as exc:
            raise InputError("ego_state", str(exc)) from None
        jobs.append(PlanJob(
            request_id=f"{request_id or 'v2'}[{i}]", navi=parse_navi(info, tensors["navi"][i].astype(np.float32)), ego_state=ego,
            candidates=c, scene=scene, images=None, top_k=1, threshold=settings.confidence_threshold,
            return_distribution=False, rule_filter=False, arrival=arrival, deadline=arrival + settings.deadline_ms / 1000.0,
        ))  # fmt: skip
    return jobs


def _encode(info, request_id, outputs: dict[str, np.ndarray], wanted: dict[str, bool]):
    tensors, blobs = [], []
    for name, binary in wanted.items():
        arr = np.ascontiguousarray(outputs[name], dtype="<f4")
        if binary:
            raw = arr.tobytes()
            blobs.append(raw)
            tensors.append(
                V2Tensor(
                    name=name,
                    shape=list(arr.shape),
                    datatype="FP32",
                    parameters={"binary_data_size": len(raw)},
                )
            )
        else:
            tensors.append(
                V2Tensor(name=name, shape=list(arr.shape), datatype="FP32", data=arr.ravel().tolist())
            )
    resp = V2InferResponse(model_name=info.name, model_version=info.version, id=request_id, outputs=tensors)
    if not blobs:
        return JSONResponse(resp.model_dump(exclude_none=True))
    header = json.dumps(resp.model_dump(exclude_none=True)).encode()
    return Response(
        header + b"".join(blobs),
        media_type="application/octet-stream",
        headers={"Inference-Header-Content-Length": str(len(header))},
    )
