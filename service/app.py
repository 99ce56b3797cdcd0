"""The FastAPI application: `create_app(settings)` builds it; the lifespan loads the model once,
warms it up, starts the batcher, and on shutdown drains queued requests before stopping."""

from __future__ import annotations

import asyncio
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
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import TypeAdapter
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from vadv2.contract.features import InputError

from .batcher import Batcher, DeadlineExceeded, Overloaded, Pending
from .decoding import SAFETENSORS, Decoder, decode_plan_body, read_body, unless_disconnected
from .docs import add_docs
from .engine import Engine
from .errors import ServiceError, error_response
from .metrics import Metrics
from .pipeline import PlanJob, encode
from .protocol import (
    ErrorEnvelope,
    GroupSpec,
    Health,
    ModelSummary,
    PlanBody,
    PlanRequest,
    PlanResponse,
    V2InferRequest,
    served_schema,
)
from .settings import Settings
from .v2 import build_router

log = logging.getLogger("vadv2.service")

UNINSTRUMENTED = {"/metrics", "/healthz", "/readyz", "/v2/health/live", "/v2/health/ready"}
# Not an HTTP status a client sees: the client has gone. The disconnect handler answers with it so
# Instrument counts the request as a disconnect, not under any status class.
CLIENT_GONE = 499
ERRORS = {code: {"model": ErrorEnvelope, "description": text} for code, text in {
    400: "malformed body", 404: "unknown model", 413: "body too large", 415: "unsupported content type",
    405: "method not allowed", 422: "invalid field", 429: "queue full (Retry-After)", 500: "internal error", 503: "not ready (Retry-After)",
    504: "deadline exceeded before the request ran",
}.items()}  # fmt: skip


class State:
    """Everything the lifespan creates: the routes reach it through `get_state`."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.metrics = Metrics()
        self.engine: Engine | None = None
        self.decoder: Decoder | None = None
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

    async def run(self, request: Request, jobs: list[PlanJob], field: str) -> list[tuple[dict, float]]:
        """decode -> **admit -> submit -> wait** -> encode: the steps /plan and v2 share, so both
        refuse alike. Admission refuses now (429) what would expire in the queue; a full queue is
        429 with none of the jobs left queued; a missed deadline 504; non-finite scores 422 on `field`.
        Returns (row, started) per job."""
        wait, deadline = self.drain_estimate_s(), min(j.deadline for j in jobs)
        # 1.2: margin for the estimate's own error; a refused request costs a retry, a late one a 504.
        if (
            self.batcher.depth()
            and time.monotonic() + 1.2 * (wait + len(jobs) * self.batch_seconds) > deadline
        ):
            self.metrics.rejections.labels("would_miss_deadline").inc()
            raise ServiceError(429, "overloaded", f"estimated queue wait {wait * 1000:.0f} ms would miss the deadline",
                               retry_after=wait)  # fmt: skip
        futures = []
        for job in jobs:
            try:
                futures.append(self.batcher.submit(job))
            except Overloaded as exc:
                for f in futures:  # the rows already queued are dropped by the batcher, not run
                    f.cancel()
                self.metrics.rejections.labels("queue_full").inc()
                raise ServiceError(429, "overloaded", str(exc), retry_after=wait) from None
        self.metrics.queue_depth.set(self.batcher.depth())
        try:
            results = await unless_disconnected(
                request,
                asyncio.wait_for(asyncio.gather(*futures), timeout=max(deadline - time.monotonic(), 0) + 5.0),
            )
        except (DeadlineExceeded, asyncio.TimeoutError) as exc:
            raise ServiceError(504, "deadline_exceeded", str(exc) or "deadline exceeded") from None
        finally:
            self.metrics.queue_depth.set(self.batcher.depth())
        if time.monotonic() > deadline:
            self.metrics.rejections.labels("deadline").inc()
            raise ServiceError(504, "deadline_exceeded", "the plan was computed after the request's deadline")
        for row, _ in results:
            if (
                not np.isfinite(row["probabilities"]).all()
                or not np.isfinite(row["candidate_probabilities"]).all()
            ):
                raise ServiceError(
                    422, "validation_error", "the inputs drove the planner to non-finite scores", field
                )
        return results

    def on_expired(self, _: Pending) -> None:
        self.metrics.rejections.labels("deadline").inc()

    def on_dropped(self, _: Pending) -> None:
        self.metrics.rejections.labels("client_gone").inc()


INSTANCE_HEADER = b"x-vadv2-instance"


class Instrument:
    """Pure ASGI middleware (cheaper per request than Starlette's BaseHTTPMiddleware): refuses
    bodies over the size limit up front, records request duration by route template and status
    class (leaving the metrics and health routes out), and names the answering process in an
    x-vadv2-instance header, so clients behind a load balancer or Ray see which replica served them."""

    def __init__(self, app, state: State):
        self.app, self.state = app, state
        self.instance = f"{socket.gethostname()}-{os.getpid()}".encode()
        self.plain_paths: set[str] | None = None  # routes FastAPI does not mark in the scope (/docs, ...)

    def route_label(self, scope) -> str:
        route = scope.get("route")
        if route is not None:
            return route.path
        if self.plain_paths is None:
            paths = (getattr(r, "path", None) for r in scope["app"].routes)  # included routers have none
            self.plain_paths = {p for p in paths if p and "{" not in p}
        return scope["path"] if scope["path"] in self.plain_paths else "unmatched"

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
            if scope["path"] not in UNINSTRUMENTED and status != CLIENT_GONE:
                self.state.metrics.request_duration.labels(
                    self.route_label(scope), f"{status // 100}xx"
                ).observe(time.perf_counter() - start)


def _document_bodies(app: FastAPI, state: State) -> None:
    """/plan and /v2 infer read their bodies by hand (JSON or binary), so FastAPI does not see
    their request models; put them in the OpenAPI components their requestBody entries point at,
    with the served model's dimensions written in (so the document is only cached once the model
    is loaded)."""

    def openapi() -> dict:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = get_openapi(
            title=app.title, version=app.version, description=app.description, routes=app.routes
        )
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        for name, adapter in (("PlanBody", TypeAdapter(PlanBody)), ("PlanRequest", TypeAdapter(PlanRequest)),
                              ("V2InferRequest", TypeAdapter(V2InferRequest))):  # fmt: skip
            js = adapter.json_schema(ref_template="#/components/schemas/{model}")
            components.update(js.pop("$defs", {}))
            components[name] = js
        if state.engine is None:
            return schema
        info, settings = state.engine.info, state.settings
        served_schema(components, groups=info.groups, d_model=info.d_model, navi_classes=list(info.spec.navi_classes),
                      ego_fields=list(info.spec.ego_state_fields), image_shape=tuple(info.spec.image_shape),
                      num_waypoints=info.vocabulary.shape[1], max_candidates=settings.max_candidates,
                      max_top_k=settings.max_top_k, threshold_range=(settings.threshold_min, settings.threshold_max))  # fmt: skip
        app.openapi_schema = schema
        return schema

    app.openapi = openapi


def get_state(request: Request) -> State:
    return request.app.state.vadv2


StateDep = Annotated[State, Depends(get_state)]


def create_app(settings: Settings | None = None, engine: Engine | None = None) -> FastAPI:
    """`engine`: one already loaded (the CLI loads it first, to report a bad model directory in
    one line); without it the lifespan loads settings.model_dir."""
    settings = settings or Settings()
    state = State(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        start = time.perf_counter()
        state.engine = engine or Engine(
            settings.model_dir, settings.intra_op_threads, settings.planner_variant, settings.max_batch_size
        )
        warm = state.engine.warm_up(settings.warmup_runs)
        info = state.engine.info
        state.metrics.model_info.info({"name": info.name, "version": info.version, "checksum": info.checksum,
                                       "planner_variant": state.engine.planner_variant})  # fmt: skip
        state.batcher = Batcher(state.engine, settings.max_batch_size, settings.max_queue_delay_ms, settings.max_queue_size,
                                on_batch=state.on_batch, on_expired=state.on_expired, on_dropped=state.on_dropped)  # fmt: skip
        state.batcher.start()
        state.decoder = Decoder(info, settings)
        await asyncio.to_thread(state.decoder.warm_up)
        state.startup_seconds = time.perf_counter() - start
        state.ready = True
        log.info("serving %s v%s (%s planner) from %s (warm-up %.2f s, ready in %.2f s)", info.name, info.version,
                 state.engine.planner_variant, settings.model_dir, warm, state.startup_seconds)  # fmt: skip
        yield
        state.ready = False
        await asyncio.to_thread(state.batcher.drain, 30.0)
        await asyncio.to_thread(state.decoder.close)

    # docs_url=None: add_docs serves /docs from local files (FastAPI's loads from a CDN).
    app = FastAPI(title="vadv2-serve", version="0.1.0", lifespan=lifespan, responses=ERRORS, docs_url=None,
                  description="VADv2 probabilistic planning over onnxruntime. Frames: ego, x forward, y left, metres, seconds.")  # fmt: skip
    app.state.vadv2 = state
    add_docs(app)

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

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        # The router's own 404 (no such route) and 405 (no such method), in the one envelope.
        type_ = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        response = error_response(exc.status_code, type_, f"{request.method} {request.url.path}: {exc.detail}",
                                  None, request.headers.get("x-request-id"))  # fmt: skip
        response.headers.update(exc.headers or {})  # Allow, for a 405
        return response

    @app.exception_handler(ClientDisconnect)
    async def _client_gone(request: Request, exc: ClientDisconnect):
        # Not an error of ours: an info line without traceback and a counter of its own. The
        # response is never delivered (the connection is gone).
        route = request.scope.get("route")
        state.metrics.client_disconnects.labels(route.path if route is not None else "unmatched").inc()
        log.info("client disconnected", extra={"request_id": request.headers.get("x-request-id"), "path": request.url.path})  # fmt: skip
        return Response(status_code=CLIENT_GONE)

    @app.exception_handler(Exception)
    async def _internal_error(request: Request, exc: Exception):
        # The id joins the client's error to the traceback in our log.
        request_id = request.headers.get("x-request-id") or uuid.uuid4().hex
        log.exception("internal error", extra={"request_id": request_id, "path": request.url.path})
        return error_response(
            500, "internal_error", "internal error; the traceback is in the server log", None, request_id
        )

    @app.post("/plan", response_model=PlanResponse, response_model_exclude_none=True,
              openapi_extra={"requestBody": {"content": {
                  "application/json": {"schema": {"$ref": "#/components/schemas/PlanBody"}},
                  SAFETENSORS: {"schema": {"type": "string", "format": "binary"},
                                "description": "safetensors: tensors named as the JSON fields (or <group>_tokens/_mask), no "
                                               "others; the PlanRequest fields as JSON strings in __metadata__"}},
                  "required": True}})  # fmt: skip
    async def plan(request: Request, st: StateDep) -> Response:
        """Plan from an encoded scene or from sensor images."""
        arrival = time.monotonic()
        if not st.ready:
            raise ServiceError(503, "not_ready", "model is loading or shutting down", retry_after=1)
        body = await read_body(request, st.settings.max_body_bytes)
        ctype = request.headers.get("content-type", "application/json").split(";")[0].strip()
        try:
            job = await unless_disconnected(request, st.decoder.run(decode_plan_body, body, ctype, arrival))
        except InputError as exc:
            raise ServiceError.from_input(exc) from None
        [(row, started)] = await st.run(request, [job], "scene")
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
            image_shape=list(info.spec.image_shape), config=m.config.to_dict(), planner_inputs=m.planner.inputs, encoder_inputs=m.encoder.inputs,
            planner_variant=st.engine.planner_variant, parity=m.parity, vocabulary=info.vocabulary.tolist() if vocabulary else None,
        )  # fmt: skip

    app.include_router(build_router(get_state))
    _document_bodies(app, state)

    @app.get("/metrics", include_in_schema=False)
    async def metrics(st: StateDep):
        if st.batcher is not None:
            st.metrics.queue_depth.set(st.batcher.depth())
        return Response(generate_latest(st.metrics.registry), media_type=CONTENT_TYPE_LATEST)

    return app
