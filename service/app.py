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

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import Response
from pydantic import TypeAdapter
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from . import routes
from .control import build_control_router
from .docs import add_docs
from .engine import Engine
from .errors import ServiceError, documented, error_response, is_v2
from .grpc_v2 import build_server as build_grpc_server
from .protocol import (
    REQUEST_ID_MAX,
    ErrorEnvelope,
    PlanBody,
    PlanRequest,
    V2InferRequest,
)
from .schema import served_paths, served_schema
from .settings import Settings
from .state import SERVED_VERSION, State, get_state
from .v2 import build_router

log = logging.getLogger("vadv2.service")

UNINSTRUMENTED = {"/metrics", "/healthz", "/readyz", "/v2/health/live", "/v2/health/ready"}
# Not an HTTP status a client sees: the client has gone. The disconnect handler answers with it so
# Instrument counts the request as a disconnect, not under any status class.
CLIENT_GONE = 499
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
        headers = dict(scope["headers"])
        length = headers.get(b"content-length", b"")
        if length.isdigit() and int(length) > limit:
            response = error_response(
                413,
                "payload_too_large",
                f"body of {int(length)} bytes exceeds the limit of {limit}",
                v2=is_v2(scope["path"]),
            )
            return await response(scope, receive, send)
        encoding = headers.get(b"content-encoding", b"").strip().lower()
        if encoding not in (b"", b"identity"):
            # Decoders read the bytes as sent: a gzip body would fail as "not valid JSON".
            response = error_response(
                415,
                "unsupported_media_type",
                f"content-encoding {encoding.decode('latin-1')!r} is not supported; send the body uncompressed",
                "Content-Encoding",
                v2=is_v2(scope["path"]),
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
                    self.route_label(scope), f"{status // 100}xx", SERVED_VERSION.get()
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
        for name, adapter in (
            ("PlanBody", TypeAdapter(PlanBody)),
            ("PlanRequest", TypeAdapter(PlanRequest)),
            ("V2InferRequest", TypeAdapter(V2InferRequest)),
        ):
            js = adapter.json_schema(ref_template="#/components/schemas/{model}")
            components.update(js.pop("$defs", {}))
            components[name] = js
        snap = state.catalog.current
        if snap is None or not snap.lineup.infos:
            return schema
        info, settings = snap.lineup.pick(None, None)[2], state.settings
        served_schema(
            components,
            groups=info.groups,
            d_model=info.d_model,
            navi_classes=list(info.spec.navi_classes),
            ego_fields=list(info.spec.ego_state_fields),
            image_shape=tuple(info.spec.image_shape),
            num_waypoints=info.vocabulary.shape[1],
            max_candidates=settings.max_candidates,
            max_top_k=settings.max_top_k,
            threshold_range=(settings.threshold_min, settings.threshold_max),
        )
        served_paths(schema["paths"], info.name)
        app.openapi_schema = schema
        return schema

    app.openapi = openapi


def header_request_id(request: Request) -> str | None:
    """The client's X-Request-ID for an error answer and the log, within the bound the body's
    request_id has (REQUEST_ID_MAX printable ASCII characters); a longer or stranger one is left
    out, not echoed (a 60 KB header came back in every error envelope)."""
    value = request.headers.get("x-request-id")
    if value and len(value) <= REQUEST_ID_MAX and value.isascii() and value.isprintable():
        return value
    return None


def install_error_handlers(app: FastAPI) -> None:
    """Every error in the one envelope; the disconnect handler counts and logs at info."""

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError):
        return error_response(
            exc.status,
            exc.type,
            exc.message,
            exc.field,
            header_request_id(request),
            exc.retry_after,
            is_v2(request.url.path),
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
            header_request_id(request),
            v2=is_v2(request.url.path),
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        # The router's own 404 (no such route) and 405 (no such method), in the one envelope.
        type_ = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        response = error_response(
            exc.status_code,
            type_,
            f"{request.method} {request.url.path}: {exc.detail}",
            None,
            header_request_id(request),
            v2=is_v2(request.url.path),
        )
        response.headers.update(exc.headers or {})  # Allow, for a 405
        return response

    @app.exception_handler(ClientDisconnect)
    async def _client_gone(request: Request, exc: ClientDisconnect):
        # Not an error of ours: an info line without traceback and a counter of its own. The
        # response is never delivered (the connection is gone).
        route = request.scope.get("route")
        get_state(request).metrics.client_disconnects.labels(
            route.path if route is not None else "unmatched"
        ).inc()
        log.info(
            "client disconnected",
            extra={"request_id": header_request_id(request), "path": request.url.path},
        )
        return Response(status_code=CLIENT_GONE)

    @app.exception_handler(Exception)
    async def _internal_error(request: Request, exc: Exception):
        # The id joins the client's error to the traceback in our log.
        request_id = header_request_id(request) or uuid.uuid4().hex
        log.exception("internal error", extra={"request_id": request_id, "path": request.url.path})
        return error_response(
            500,
            "internal_error",
            "internal error; the traceback is in the server log",
            None,
            request_id,
            v2=is_v2(request.url.path),
        )


async def _poll(state: State) -> None:
    """poll mode: the repository read again every repository_poll_s; a version that fails to
    load is logged and left out, the others serve."""
    while True:
        await asyncio.sleep(state.settings.repository_poll_s)
        try:
            await state.catalog.reconcile()
        except Exception:  # a poll must not end the polling
            log.exception("repository poll failed")


def create_app(settings: Settings | None = None, engine: Engine | None = None) -> FastAPI:
    """`engine`: model_dir already loaded (the CLI loads it first, to report a bad model
    directory in one line); without it the lifespan loads what the settings name."""
    settings = settings or Settings()
    state = State(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        start = time.perf_counter()
        await state.catalog.start(preloaded=engine)
        snap = state.catalog.current
        poller = None
        if settings.model_control_mode == "poll":
            poller = asyncio.create_task(_poll(state))
        grpc_server = None
        if settings.allow_grpc:
            grpc_server = build_grpc_server(state)
            await grpc_server.start()
        state.startup_seconds = time.perf_counter() - start
        state.ready = True
        log.info(
            "serving %s from %s on HTTP %s:%d%s (ready in %.2f s)",
            ", ".join(
                f"{s.info.name} v{s.info.version} ({s.role}, {s.engine.planner_variant} planner on "
                f"{s.engine.provider})"
                for s in snap.served.values()
            ),
            settings.model_repository or settings.model_dir,
            settings.host,
            settings.port,
            f" and gRPC :{settings.grpc_port}" if settings.allow_grpc else "",
            state.startup_seconds,
        )
        yield
        state.ready = False
        if poller is not None:
            poller.cancel()
        if grpc_server is not None:
            # New calls are refused from here; the ones in flight finish first (SIGTERM drains
            # gRPC as uvicorn drains HTTP).
            await grpc_server.stop(grace=30.0)
        await state.catalog.close()

    # docs_url=None: add_docs serves /docs from local files (FastAPI's loads from a CDN). ReDoc
    # is off: no installed package bundles its script, so FastAPI's /redoc is blank offline.
    app = FastAPI(
        title="vadv2-serve",
        version="0.1.0",
        lifespan=lifespan,
        responses=documented(ErrorEnvelope),
        docs_url=None,
        redoc_url=None,
        description="VADv2 probabilistic planning over onnxruntime. Frames: ego, x forward, y left, metres, seconds.",
    )
    app.state.vadv2 = state
    add_docs(app)

    app.add_middleware(Instrument, state=state)
    install_error_handlers(app)
    app.include_router(routes.router)
    app.include_router(build_router(get_state))
    app.include_router(build_control_router(get_state))
    _document_bodies(app, state)

    return app
