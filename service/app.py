"""The FastAPI application: `create_app(settings)` builds it; the lifespan loads the model once,
warms it up, starts the batcher, and on shutdown drains queued requests before stopping."""

from __future__ import annotations

import asyncio
import json
import logging
import os
import socket
import time
import uuid
from contextlib import asynccontextmanager
from typing import Annotated

import numpy as np
from fastapi import Depends, FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import ValidationError

from .batcher import Batcher, DeadlineExceeded, Overloaded, Pending
from .engine import Engine
from .metrics import Metrics
from .pipeline import InputError, decode, encode
from .protocol import (
    ErrorBody,
    ErrorEnvelope,
    GroupSpec,
    Health,
    ModelSummary,
    PlanRequest,
    PlanResponse,
    V2InferRequest,
)
from .settings import Settings
from .tensors import TensorError, read_safetensors
from .v2 import build_router

log = logging.getLogger("vadv2.service")

SAFETENSORS = "application/x-safetensors"
UNINSTRUMENTED = {"/metrics", "/healthz", "/readyz", "/v2/health/live", "/v2/health/ready"}
ERRORS = {code: {"model": ErrorEnvelope, "description": text} for code, text in {
    400: "malformed body", 404: "unknown model", 413: "body too large", 415: "unsupported content type",
    422: "invalid field", 429: "queue full (Retry-After)", 500: "internal error", 503: "not ready (Retry-After)",
    504: "deadline exceeded before the request ran",
}.items()}  # fmt: skip


class ServiceError(Exception):
    def __init__(
        self,
        status: int,
        type_: str,
        message: str,
        field: str | None = None,
        retry_after: float | None = None,
    ):
        super().__init__(message)
        self.status, self.type, self.message, self.field, self.retry_after = (
            status,
            type_,
            message,
            field,
            retry_after,
        )


def error_response(
    status: int, type_: str, message: str, field=None, request_id=None, retry_after=None
) -> JSONResponse:
    body = ErrorEnvelope(
        error=ErrorBody(code=status, type=type_, message=message, field=field, request_id=request_id)
    )
    headers = {"Retry-After": str(max(1, round(retry_after)))} if retry_after is not None else None
    return JSONResponse(body.model_dump(), status_code=status, headers=headers)


class State:
    """Everything the lifespan creates: the routes reach it through `get_state`."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.metrics = Metrics()
        self.engine: Engine | None = None
        self.batcher: Batcher | None = None
        self.ready = False
        self.startup_seconds = 0.0
        # Running average of the time one batch occupies the worker, for Retry-After and admission.
        # Back-to-back batches are timed end to end, so the HTTP work that shares the cores with
        # inference under load is counted (timing the graph alone underestimated by ~20 %).
        self.batch_seconds = 0.05
        self._last_batch_end = 0.0

    def drain_estimate_s(self) -> float:
        """Seconds until the current queue has drained: what a refused client should wait."""
        batches = self.batcher.depth() / self.settings.max_batch_size if self.batcher else 1
        return batches * self.batch_seconds

    def on_batch(self, batch: list[Pending], started: float) -> None:
        m = self.metrics
        m.batch_size.observe(len(batch))
        end = time.monotonic()
        busy = started - self._last_batch_end < 0.005  # the worker went straight from one batch to this
        self.batch_seconds = 0.9 * self.batch_seconds + 0.1 * (
            end - (self._last_batch_end if busy else started)
        )
        self._last_batch_end = end
        job = batch[0].job
        m.inference.labels("planner").observe(job.timings.get("planner_ms", 0.0) / 1000.0)
        if any(p.job.images is not None for p in batch):
            m.inference.labels("encoder").observe(
                max(p.job.timings.get("encoder_ms", 0.0) for p in batch) / 1000.0
            )
        for p in batch:
            m.queue_wait.observe(max(started - p.job.arrival - p.job.decode_ms / 1000.0, 0.0))

    def on_expired(self, _: Pending) -> None:
        self.metrics.rejections.labels("deadline").inc()


INSTANCE_HEADER = b"x-vadv2-instance"


class Instrument:
    """Pure ASGI middleware (cheaper per request than Starlette's BaseHTTPMiddleware): refuses
    bodies over the size limit up front, records request duration by route template and status
    class (leaving the metrics and health routes out), and names the answering process in an
    x-vadv2-instance header, so clients behind a load balancer or Ray see which replica served them."""

    def __init__(self, app, state: State):
        self.app, self.state = app, state
        self.instance = f"{socket.gethostname()}-{os.getpid()}".encode()

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start = time.perf_counter()
        limit = self.state.settings.max_body_bytes
        length = dict(scope["headers"]).get(b"content-length", b"")
        if length.isdigit() and int(length) > limit:
            response = error_response(
                413, "payload_too_large", f"body of {int(length)} bytes exceeds the limit of {limit}"
            )
            return await response(scope, receive, send)
        status = 500

        async def send_status(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message = {
                    **message,
                    "headers": [*message.get("headers", []), (INSTANCE_HEADER, self.instance)],
                }
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            if scope["path"] not in UNINSTRUMENTED:
                route = scope.get("route")
                path = route.path if route is not None else "unmatched"
                self.state.metrics.request_duration.labels(path, f"{status // 100}xx").observe(
                    time.perf_counter() - start
                )


def _document_bodies(app: FastAPI, models: list) -> None:
    """/plan and /v2 infer read their bodies by hand (JSON or binary), so FastAPI does not see
    their request models; put them in the OpenAPI components their requestBody entries point at."""

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = get_openapi(
                title=app.title, version=app.version, description=app.description, routes=app.routes
            )
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            for model in models:
                js = model.model_json_schema(ref_template="#/components/schemas/{model}")
                components.update(js.pop("$defs", {}))
                components[model.__name__] = js
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi


def get_state(request: Request) -> State:
    return request.app.state.vadv2


StateDep = Annotated[State, Depends(get_state)]


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    state = State(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        start = time.perf_counter()
        state.engine = Engine(settings.model_dir, settings.intra_op_threads, settings.planner_variant)
        warm = state.engine.warm_up(settings.warmup_runs)
        info = state.engine.info
        state.metrics.model_info.info({"name": info.name, "version": info.version, "checksum": info.checksum})
        state.batcher = Batcher(state.engine, settings.max_batch_size, settings.max_queue_delay_ms, settings.max_queue_size,
                                on_batch=state.on_batch, on_expired=state.on_expired)  # fmt: skip
        state.batcher.start()
        state.startup_seconds = time.perf_counter() - start
        state.ready = True
        log.info("serving %s v%s from %s (warm-up %.2f s, ready in %.2f s)", info.name, info.version, settings.model_dir,
                 warm, state.startup_seconds)  # fmt: skip
        yield
        state.ready = False
        await asyncio.to_thread(state.batcher.drain, 30.0)

    app = FastAPI(title="vadv2-serve", version="0.1.0", lifespan=lifespan, responses=ERRORS,
                  description="VADv2 probabilistic planning over onnxruntime. Frames: ego, x forward, y left, metres, seconds.")  # fmt: skip
    app.state.vadv2 = state

    app.add_middleware(Instrument, state=state)

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError):
        return error_response(
            exc.status, exc.type, exc.message, exc.field, request.headers.get("x-request-id"), exc.retry_after
        )

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError):
        first = exc.errors()[0]
        loc = ".".join(str(p) for p in first["loc"] if p != "body")
        return error_response(
            422,
            "validation_error",
            f"{loc}: {first['msg']}",
            loc or None,
            request.headers.get("x-request-id"),
        )

    @app.exception_handler(Exception)
    async def _internal_error(request: Request, exc: Exception):
        # The id joins the client's error to the traceback in our log.
        request_id = request.headers.get("x-request-id") or uuid.uuid4().hex
        log.exception("internal error", extra={"request_id": request_id, "path": request.url.path})
        return error_response(
            500, "internal_error", "internal error; the traceback is in the server log", None, request_id
        )

    async def read_plan_request(request: Request) -> tuple[PlanRequest, dict[str, np.ndarray]]:
        body = await request.body()
        if len(body) > settings.max_body_bytes:
            raise ServiceError(
                413,
                "payload_too_large",
                f"body of {len(body)} bytes exceeds the limit of {settings.max_body_bytes}",
            )
        ctype = request.headers.get("content-type", "application/json").split(";")[0].strip()
        try:
            if ctype == "application/json":
                try:
                    payload = json.loads(body)
                except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                    raise ServiceError(400, "bad_request", f"body is not valid JSON ({exc})") from None
                return PlanRequest.model_validate(payload), {}
            if ctype == SAFETENSORS:
                tensors, metadata = read_safetensors(body, max_elements=settings.max_body_bytes)
                fields = {}
                for key, text in metadata.items():
                    try:
                        fields[key] = json.loads(text)
                    except json.JSONDecodeError:
                        fields[key] = text  # plain strings (navi="follow_lane", request_id) need no quoting
                fields.setdefault("navi", 0 if "navi" in tensors else None)
                fields.setdefault("ego_state", [])
                return PlanRequest.model_validate(fields), tensors
        except TensorError as exc:
            raise ServiceError(422, "validation_error", str(exc), exc.field) from None
        except ValidationError as exc:
            first = exc.errors()[0]
            loc = ".".join(str(p) for p in first["loc"])
            raise ServiceError(422, "validation_error", f"{loc}: {first['msg']}", loc or None) from None
        raise ServiceError(
            415, "unsupported_media_type", f"content-type {ctype!r}; send application/json or {SAFETENSORS}"
        )

    @app.post("/plan", response_model=PlanResponse, response_model_exclude_none=True,
              openapi_extra={"requestBody": {"content": {
                  "application/json": {"schema": {"$ref": "#/components/schemas/PlanRequest"}},
                  SAFETENSORS: {"schema": {"type": "string", "format": "binary"},
                                "description": "safetensors: tensors named as the JSON fields (or <group>_tokens/_mask); "
                                               "other fields as JSON strings in __metadata__"}},
                  "required": True}})  # fmt: skip
    async def plan(request: Request, st: StateDep) -> Response:
        """Plan from an encoded scene or from sensor images."""
        arrival = time.monotonic()
        if not st.ready:
            raise ServiceError(503, "not_ready", "model is loading or shutting down", retry_after=1)
        req, tensors = await read_plan_request(request)
        try:
            job = decode(req, tensors, st.engine.info, st.settings, arrival)
        except InputError as exc:
            raise ServiceError(exc.status, "validation_error", str(exc), exc.field) from None
        wait = st.drain_estimate_s()
        # 1.2: margin for the estimate's own error; a refused request costs a retry, a late one a 504.
        if st.batcher.depth() and time.monotonic() + 1.2 * (wait + st.batch_seconds) > job.deadline:
            # Admission control: a request that would expire in the queue is refused now (429,
            # retry later) instead of waiting to become a 504.
            st.metrics.rejections.labels("would_miss_deadline").inc()
            raise ServiceError(
                429,
                "overloaded",
                f"estimated queue wait {wait * 1000:.0f} ms would miss the deadline",
                retry_after=wait,
            )
        try:
            future = st.batcher.submit(job)
        except Overloaded as exc:
            st.metrics.rejections.labels("queue_full").inc()
            raise ServiceError(429, "overloaded", str(exc), retry_after=wait) from None
        st.metrics.queue_depth.set(st.batcher.depth())
        try:
            row, started = await asyncio.wait_for(
                future, timeout=max(job.deadline - time.monotonic(), 0) + 5.0
            )
        except (DeadlineExceeded, asyncio.TimeoutError) as exc:
            raise ServiceError(504, "deadline_exceeded", str(exc) or "deadline exceeded") from None
        finally:
            st.metrics.queue_depth.set(st.batcher.depth())
        if time.monotonic() > job.deadline:
            st.metrics.rejections.labels("deadline").inc()
            raise ServiceError(504, "deadline_exceeded", "the plan was computed after the request's deadline")
        response = encode(job, row, st.engine.info, started)
        st.metrics.decisions.labels(response.decision.planner).inc()
        log.info("plan", extra={"request_id": job.request_id, "decision": response.decision.planner, "top1": response.confidence.top1,
                                "total_ms": round(response.timings.total_ms, 2), "batch_size": response.timings.batch_size})  # fmt: skip
        # Serialised here, once: returning the model would make FastAPI validate it again.
        return Response(response.model_dump_json(exclude_none=True), media_type="application/json")

    @app.get("/healthz", response_model=Health)
    async def healthz() -> Health:
        """Liveness: the process answers."""
        return Health(status="alive")

    @app.get("/readyz", response_model=Health)
    async def readyz(st: StateDep):
        """Readiness: the model is loaded and warmed up."""
        if not st.ready:
            return error_response(503, "not_ready", "model is loading or shutting down", retry_after=1)
        return Health(status="ready")

    @app.get("/model", response_model=ModelSummary, response_model_exclude_none=True)
    async def model(
        st: StateDep,
        vocabulary: Annotated[bool, Query(description="include the (N, T, 2) vocabulary")] = False,
    ):
        """The served model: identity, inputs and their units, and optionally the vocabulary."""
        if st.engine is None:
            raise ServiceError(503, "not_ready", "model is loading", retry_after=1)
        info = st.engine.info
        m = info.manifest
        return ModelSummary(
            name=info.name, version=info.version, checksum=info.checksum, vocabulary_size=len(info.vocabulary),
            num_waypoints=info.vocabulary.shape[1], dt=info.dt, navi_classes=list(info.spec.navi_classes),
            ego_state_fields=list(info.spec.ego_state_fields),
            scene_groups=[GroupSpec(name=g, default_size=s, d_model=info.d_model) for g, s in info.groups],
            image_shape=list(info.spec.image_shape), config=m["config"], planner_inputs=m["planner"]["inputs"], encoder_inputs=m["encoder"]["inputs"],
            parity=m.get("parity", {}), vocabulary=info.vocabulary.tolist() if vocabulary else None,
        )  # fmt: skip

    app.include_router(build_router(get_state, ServiceError))
    _document_bodies(app, [PlanRequest, V2InferRequest])

    @app.get("/metrics", include_in_schema=False)
    async def metrics(st: StateDep):
        if st.batcher is not None:
            st.metrics.queue_depth.set(st.batcher.depth())
        return Response(generate_latest(st.metrics.registry), media_type=CONTENT_TYPE_LATEST)

    return app
