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

import importlib.metadata
import json
import time
from typing import get_args

import numpy as np
from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError

from vadv2.contract.dtypes import dtype_names
from vadv2.contract.features import InputError

from .decoding import parse_json, validation_error
from .errors import ServiceError, documented
from .pipeline import PlanJob, parse_array, parse_navi, parse_scene_group, switching
from .protocol import (
    MAX_COORD_M,
    MAX_INPUT_ABS,
    Health,
    ShadowSummary,
    V2Error,
    V2InferRequest,
    V2InferResponse,
    V2ModelMetadata,
    V2OutputName,
    V2ServerMetadata,
    V2Tensor,
    V2TensorMeta,
)
from .tensors import element_count

V2_DTYPES = dtype_names("v2")
JSON_NAMES = dtype_names("json")  # the manifest's tensor specs name types as JSON does
V2_NAMES = {np.dtype(v): k for k, v in V2_DTYPES.items()}
HEADER_LENGTH = "inference-header-content-length"
SERVER_NAME = "vadv2-serve"
SERVER_VERSION = importlib.metadata.version("vadv2-serve")
OUTPUTS = get_args(V2OutputName)
HEADER_NAME = "Inference-Header-Content-Length"

# The body and the answer come as JSON or, in the binary tensor extension, as a JSON header and
# raw tensors after it; the header parameter gives that JSON header's length.
INFER_OPENAPI = {
    "parameters": [
        {
            "name": HEADER_NAME,
            "in": "header",
            "required": False,
            "schema": {"type": "integer", "minimum": 0},
            "description": "the byte length of the JSON header before the binary tensors: required with an "
            "application/octet-stream body, at most the body's length; absent, the whole body is JSON",
        }
    ],
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": {"$ref": "#/components/schemas/V2InferRequest"}},
            "application/octet-stream": {
                "schema": {"type": "string", "format": "binary"},
                "description": f"binary tensor extension: a V2InferRequest JSON header ({HEADER_NAME} bytes), "
                "then each input with parameters.binary_data_size as raw little-endian bytes, in order",
            },
        },
    },
    "responses": {
        "200": {
            "description": "the outputs asked for, as JSON or, with parameters.binary_data on an output, "
            "a JSON header and raw tensors",
            "headers": {
                HEADER_NAME: {
                    "schema": {"type": "integer", "minimum": 0},
                    "description": "with an application/octet-stream answer: the byte length of its JSON header",
                }
            },
            "content": {
                "application/octet-stream": {
                    "schema": {"type": "string", "format": "binary"},
                    "description": f"a V2InferResponse JSON header ({HEADER_NAME} bytes), then each output "
                    "with parameters.binary_data_size as raw little-endian float32, in order",
                }
            },
        }
    },
}


def _shape(spec_shape: list) -> list[int]:
    return [-1 if isinstance(d, str) else int(d) for d in spec_shape]


def build_router(get_state) -> APIRouter:
    router = APIRouter(prefix="/v2", tags=["open inference protocol v2"], responses=documented(V2Error))

    def pick(st, name: str, version: str):
        snap = st.catalog.current
        if snap is None:
            raise ServiceError(503, "not_ready", "model is loading", retry_after=1)
        try:
            name, version, _ = snap.lineup.pick(name, version, "version")
            return snap, snap.get(name, version).info
        except InputError as exc:
            raise ServiceError.from_input(exc) from None

    @router.get("", response_model=V2ServerMetadata)
    async def server_metadata() -> V2ServerMetadata:
        return V2ServerMetadata(
            name=SERVER_NAME, version=SERVER_VERSION, extensions=["binary_tensor_data", "model_repository"]
        )

    @router.get("/health/live", response_model=Health)
    async def live() -> Health:
        return Health(status="alive")

    @router.get("/health/ready", response_model=Health)
    async def ready(request: Request):
        if not get_state(request).ready:
            raise ServiceError(503, "not_ready", "model is loading or shutting down", retry_after=1)
        return Health(status="ready")

    def metadata_of(request: Request, name: str, version: str) -> V2ModelMetadata:
        snap, info = pick(get_state(request), name, version)
        return model_metadata(info, [version] if version else list(snap.lineup.infos[name]))

    def ready_of(request: Request, name: str, version: str) -> Health:
        st = get_state(request)
        pick(st, name, version)
        if not st.ready:
            raise ServiceError(503, "not_ready", "model is loading or shutting down", retry_after=1)
        return Health(status="ready")

    async def infer_on(request: Request, name: str, version: str):
        arrival = time.monotonic()
        st = get_state(request)
        header_length = request.headers.get(HEADER_LENGTH)
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if header_length is None and ctype == "application/octet-stream":
            # Without it the whole body is read as JSON, and raw tensors failed as "not valid JSON".
            raise ServiceError(
                400,
                "bad_request",
                "required with an application/octet-stream body: the byte length of the JSON header "
                "that comes before the binary tensors",
                HEADER_NAME,
            )
        with st.hold() as snap:
            pick(st, name, version)  # a 404 before the body is read
            request_id, wanted, jobs = await st.decode(
                request, snap, decode_v2_body, header_length, arrival, name, version
            )
            rows = [row for row, _ in await st.run(request, snap, jobs, "inputs")]
            info = snap.get(jobs[0].model, jobs[0].version).info
        outputs = {k: np.stack([r[k] for r in rows]) for k in OUTPUTS}
        return _encode(info, request_id, outputs, wanted)

    @router.get("/models/{name}", response_model=V2ModelMetadata)
    async def metadata(name: str, request: Request) -> V2ModelMetadata:
        return metadata_of(request, name, "")

    @router.get("/models/{name}/versions/{version}", response_model=V2ModelMetadata)
    async def version_metadata(name: str, version: str, request: Request) -> V2ModelMetadata:
        return metadata_of(request, name, version)

    @router.get("/models/{name}/ready", response_model=Health)
    async def model_ready(name: str, request: Request):
        return ready_of(request, name, "")

    @router.get("/models/{name}/versions/{version}/ready", response_model=Health)
    async def version_ready(name: str, version: str, request: Request):
        return ready_of(request, name, version)

    @router.post("/models/{name}/infer", response_model=V2InferResponse, openapi_extra=INFER_OPENAPI)
    async def infer(name: str, request: Request):
        return await infer_on(request, name, "")

    @router.post(
        "/models/{name}/versions/{version}/infer", response_model=V2InferResponse, openapi_extra=INFER_OPENAPI
    )
    async def version_infer(name: str, version: str, request: Request):
        return await infer_on(request, name, version)

    @router.get("/models/{name}/shadow", response_model=ShadowSummary)
    async def shadow(name: str, request: Request) -> ShadowSummary:
        """The shadow version against the primary on the live traffic since the pair was set."""
        st = get_state(request)
        snap, _ = pick(st, name, "")
        if snap.shadow is None or snap.shadow.info.name != name:
            raise ServiceError(
                404, "not_found", f"{name} has no shadow version (shadow_version names one)", "shadow_version"
            )
        return st.shadow.summary(name)

    return router


def model_metadata(info, versions: list[str]) -> V2ModelMetadata:
    """The planner graph's inputs and outputs as v2 tensor metadata (HTTP and gRPC alike)."""

    def meta(specs) -> list[V2TensorMeta]:
        return [
            V2TensorMeta(name=s.name, datatype=V2_NAMES[np.dtype(JSON_NAMES[s.dtype])], shape=_shape(s.shape))
            for s in specs
        ]

    m = info.manifest.planner
    return V2ModelMetadata(
        name=info.name,
        versions=versions,
        platform="onnxruntime_onnx",
        inputs=meta(m.inputs),
        outputs=meta(m.outputs),
    )


def decode_v2_body(
    body: bytes, header_length: str | None, arrival: float, name: str, version: str, *, lineup, settings
):
    """A v2 infer body (JSON, or JSON header + binary tensors) for model `name` (version: "" for
    the newest serving) -> (request id, {output: binary?}, one PlanJob per batch row). Runs in a
    decode worker for large bodies."""
    name, version, info = lineup.pick(name, version, "version")
    if header_length is None:
        header_len = len(body)
    # isdecimal, not isdigit: '²' is a digit that int() refuses.
    elif header_length.isascii() and header_length.isdecimal() and int(header_length) <= len(body):
        header_len = int(header_length)
    else:
        raise InputError(
            HEADER_NAME,
            f"must be a byte count between 0 and the body's {len(body)} bytes",
            400,
            "bad_request",
        )
    try:
        payload = parse_json(memoryview(body)[:header_len])
    except InputError as exc:
        if header_length is None:
            raise
        raise InputError(
            HEADER_NAME,
            f"the first {header_len} bytes must be the JSON header: {exc.message}",
            400,
            "bad_request",
        ) from None
    try:
        req = V2InferRequest.model_validate(payload)
    except ValidationError as exc:
        raise validation_error(exc) from None
    wanted = {o.name: o.parameters is not None and o.parameters.binary_data for o in req.outputs or []} or {
        k: False for k in OUTPUTS
    }
    tensors = _decode_inputs(req, memoryview(body)[header_len:], settings.max_body_bytes)
    deadline = arrival + settings.deadline_ms / 1000.0
    return req.id, wanted, plan_jobs(info, (name, version), settings, tensors, req.id, arrival, deadline)


def input_dtype(seen: dict, name: str, datatype: str) -> str:
    """The numpy type of an input's v2 datatype (HTTP and gRPC alike), refusing an input given
    twice or a datatype the planner does not take."""
    if name in seen:
        raise InputError(name, "given twice; each input once")
    dtype = V2_DTYPES.get(datatype)
    if dtype is None:
        raise InputError(name, f"datatype {datatype!r} not supported; expected one of {sorted(V2_DTYPES)}")
    return dtype


def _decode_inputs(req: V2InferRequest, binary: memoryview, max_elements: int) -> dict[str, np.ndarray]:
    out, offset = {}, 0
    for t in req.inputs:
        dtype = input_dtype(out, t.name, t.datatype)
        count = element_count(t.name, t.shape, max_elements)
        size = (t.parameters or {}).get("binary_data_size")
        if size is not None:
            nbytes = count * np.dtype(dtype).itemsize
            if type(size) is not int or size != nbytes or offset + size > len(binary):
                raise InputError(
                    t.name,
                    f"binary_data_size must be the integer {nbytes} (shape {t.shape} of {t.datatype}) within the body",
                )
            arr = np.frombuffer(binary[offset : offset + size], dtype=dtype).reshape(t.shape)
            offset += size
        else:
            if t.data is None:
                raise InputError(t.name, "needs data or parameters.binary_data_size")
            try:
                # Read as JSON gave it first: numpy would turn the string "false" into True.
                parsed = np.asarray(t.data)
                if parsed.dtype.kind not in ("b" if t.datatype == "BOOL" else "iuf"):
                    raise ValueError(parsed.dtype.kind)
                arr = parsed.astype(dtype).reshape(t.shape)
            except (TypeError, ValueError, OverflowError, RecursionError):
                form = "true/false" if t.datatype == "BOOL" else "JSON numbers"
                raise InputError(
                    t.name, f"data does not fill shape {t.shape} with {t.datatype} values ({form})"
                ) from None
        out[t.name] = arr
    if offset != len(binary):
        raise InputError(
            "inputs",
            f"the body has {len(binary) - offset} bytes after the last binary tensor's binary_data_size",
        )
    return out


def plan_jobs(
    info,
    served: tuple[str, str],
    settings,
    tensors: dict[str, np.ndarray],
    request_id,
    arrival: float,
    deadline: float,
) -> list[PlanJob]:
    """The planner graph's named input tensors (a batch) -> one PlanJob per row for the `served`
    (name, version), each checked as /plan checks its fields (HTTP and gRPC v2 alike)."""
    needed = [f"{g}_{p}" for g, _ in info.groups for p in ("tokens", "mask")] + ["navi", "ego_state"]
    missing = [n for n in needed if n not in tensors]
    unknown = set(tensors) - set(needed) - {"candidates"}
    if missing or unknown:
        raise InputError(
            "inputs",
            f"expected inputs {needed} (+ optional candidates); missing {missing}, unknown {sorted(unknown)}",
        )
    for name, arr in tensors.items():
        if arr.ndim == 0:
            raise InputError(name, "needs a batch dimension first")
    b = len(tensors["navi"])
    # Each row is one queued job: a batch beyond the queue could never be admitted whole.
    if not 1 <= b <= settings.max_queue_size:
        raise InputError("navi", f"batch size must be between 1 and {settings.max_queue_size}, got {b}")
    t = info.vocabulary.shape[1]
    cands = tensors.get("candidates", np.zeros((b, 0, t, 2), np.float32))
    for name, arr in tensors.items():
        if len(arr) != b:
            raise InputError(name, f"every input needs the same batch size {b} on its first dimension")
    rule = switching(info.manifest.switching, settings)
    jobs = []
    for i in range(b):
        scene = {
            g: parse_scene_group(info, g, tensors[f"{g}_tokens"][i], tensors[f"{g}_mask"][i])
            for g, _ in info.groups
        }
        c = parse_array("candidates", cands[i], "float32", 3, max_abs=MAX_COORD_M)
        if c.shape[1:] != (t, 2) or len(c) > settings.max_candidates:
            raise InputError("candidates", f"expected (B, K, {t}, 2) with K <= {settings.max_candidates}")
        ego = info.spec.ego_state(tensors["ego_state"][i])  # InputError naming ego_state
        if np.abs(ego).max(initial=0) > MAX_INPUT_ABS:
            raise InputError("ego_state", f"values beyond +-{MAX_INPUT_ABS:g}")
        jobs.append(
            PlanJob(
                request_id=f"{request_id or 'v2'}[{i}]",
                navi=parse_navi(info, tensors["navi"][i]),  # a (C,) one-hot row or a class index
                ego_state=ego,
                candidates=c,
                scene=scene,
                images=None,
                top_k=1,
                threshold=rule.confidence_threshold,
                return_distribution=False,
                rule_filter=False,
                arrival=arrival,
                deadline=deadline,
                model=served[0],
                version=served[1],
            )
        )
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
        headers={HEADER_NAME: str(len(header))},
    )
