"""`vadv2-serve`: serve a model directory over HTTP (uvicorn)."""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import sys

from pydantic import ValidationError

from .logs import configure
from .protocol import ErrorBody, ErrorEnvelope
from .settings import Settings, unknown_environment

log = logging.getLogger("vadv2.service")


def bounded_http(settings: Settings) -> type[asyncio.Protocol]:
    """uvicorn's httptools protocol with read deadlines and a header size limit. uvicorn bounds
    idle keep-alive connections but not the time a client takes to send a request, so a client
    sending its headers a byte at a time holds a connection (and a file descriptor) forever. This
    one closes a connection whose headers are not complete header_timeout_s after the connection
    (or the request) began, or whose body is not complete body_timeout_s after its headers; a
    handler still reading the body sees a client disconnect. Nor does httptools bound the size of
    the request line, headers or chunked trailers, which it buffers whole (one 80 MB header line
    in 8 s took the server's RSS from 206 to 356 MB, and ten such connections would take GBs):
    past max_header_bytes the answer is 431 and the connection is closed."""
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    header_timeout_s, body_timeout_s = settings.header_timeout_s, settings.body_timeout_s
    limit = settings.max_header_bytes
    too_large = headers_too_large(limit)
    too_large_headers = [(b"content-type", b"application/json"), (b"connection", b"close")]
    too_large_response = (
        b"HTTP/1.1 431 Request Header Fields Too Large\r\n"
        + b"".join(name + b": " + value + b"\r\n" for name, value in too_large_headers)
        + b"content-length: %d\r\n\r\n" % len(too_large)
        + too_large
    )

    async def too_large_app(scope, receive, send) -> None:
        await send({"type": "http.response.start", "status": 431, "headers": too_large_headers})
        await send({"type": "http.response.body", "body": too_large})

    class BoundedHttpToolsProtocol(HttpToolsProtocol):
        _read_timer: asyncio.TimerHandle | None = None
        # What the parser buffers itself is every byte of a request that is not body: the request
        # line, the headers, chunk sizes and trailers. Counted per request from the first read
        # that lies wholly after its start (how a read that also ended the request before splits
        # is not known), so a legitimate request is never over-counted, and an endless line is cut
        # off within max_header_bytes plus one read.
        _framing = 0  # non-body bytes of the current request
        _body = 0  # body bytes of the current request
        _read_body = 0  # body bytes of the read being parsed
        _began_in_read = False
        _in_headers = True

        def _arm(self, seconds: float) -> None:
            self._disarm()
            self._read_timer = self.loop.call_later(seconds, self._too_slow)

        def _disarm(self) -> None:
            if self._read_timer is not None:
                self._read_timer.cancel()
                self._read_timer = None

        def _too_slow(self) -> None:
            self._read_timer = None
            if not self.transport.is_closing():
                log.info(
                    "closing a connection that was too slow to send its request",
                    extra={"client": self.client},
                )
                self.transport.close()

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._arm(header_timeout_s)

        def connection_lost(self, exc) -> None:
            self._disarm()
            super().connection_lost(exc)

        def data_received(self, data: bytes) -> None:
            self._read_body, self._began_in_read = 0, False
            super().data_received(data)
            if self._began_in_read or self.transport.is_closing():
                return
            self._framing += len(data) - self._read_body
            # Past the headers: chunk sizes and trailers, as many bytes as the body and the limit.
            if self._framing > limit + (0 if self._in_headers else self._body):
                log.info("refusing a request over max_header_bytes", extra={"client": self.client})
                # Headers of a pipelined request arriving while an earlier response is still being
                # sent: a 431 written now would land inside that response, so just close.
                if self.cycle is None or self.cycle.response_complete:
                    self.transport.write(too_large_response)
                self.transport.close()

        def on_message_begin(self) -> None:
            super().on_message_begin()
            self._framing = self._body = 0
            self._began_in_read = self._in_headers = True
            self._arm(header_timeout_s)

        def on_headers_complete(self) -> None:
            self._in_headers = False
            # The exact size, for headers that arrived in the read that began the request.
            if len(self.url) + sum(len(name) + len(value) for name, value in self.headers) > limit:
                app, self.app = self.app, too_large_app
                try:
                    super().on_headers_complete()
                finally:
                    self.app = app
            else:
                super().on_headers_complete()
            self._arm(body_timeout_s)

        def on_body(self, body: bytes) -> None:
            self._read_body += len(body)
            self._body += len(body)
            super().on_body(body)

        def on_message_complete(self) -> None:
            super().on_message_complete()
            self._disarm()

    return BoundedHttpToolsProtocol


def headers_too_large(limit: int) -> bytes:
    """The 431's body, in the error envelope (the protocol answers it: the app never sees the request)."""
    error = ErrorBody(
        code=431,
        type="headers_too_large",
        message=f"the request line and headers exceed max_header_bytes ({limit} bytes)",
    )
    return ErrorEnvelope(error=error).model_dump_json().encode()


def _drained(signum, frame) -> None:
    """uvicorn drains on SIGTERM, then re-raises the signal so that its default action ends the
    process (status 143). A drained shutdown is a clean exit: this handler takes that re-raised
    signal, so main() returns 0."""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="vadv2-serve",
        description="Serve VADv2 behind POST /plan. Every option also reads from VADV2_<NAME> (e.g. VADV2_PORT).",
    )
    for name, info in Settings.model_fields.items():
        # default=None: a flag that is not given leaves the setting to VADV2_<NAME> or its default,
        # so the help states the setting's default itself.
        default = info.get_default(call_default_factory=True)
        # A setting whose None default means something says what in its description.
        shown = "" if default is None and "(default: " in info.description else f"default {default}; "
        parser.add_argument(
            f"--{name.replace('_', '-')}",
            dest=name,
            default=None,
            help=f"{info.description} ({shown}env VADV2_{name.upper()})",
        )
    args = parser.parse_args(argv)
    try:
        settings = Settings(**{k: v for k, v in vars(args).items() if v is not None})
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "settings"
        print(f"vadv2-serve: error: {where}: {first['msg']}", file=sys.stderr)  # noqa: T201
        return 2
    configure(settings.log_level, settings.log_format)
    import uvicorn

    from .app import create_app
    from .engine import Engine, ModelDirError, load_manifest
    from .versions import Catalog

    # Loaded (or, from a repository, checked) here, not in the lifespan: a bad model directory is
    # one line and status 2, as a missing one is, instead of a traceback in uvicorn's lifespan log.
    engine = None
    try:
        if settings.model_repository is None:
            engine = Engine.from_settings(settings)
        else:
            catalog = Catalog(settings, None, None)
            wanted = catalog.wanted()
            if settings.shadow_version and all(role != "shadow" for _, role in wanted.values()):
                # Not an error: in poll or explicit mode the folder may be exported later.
                log.warning(
                    "shadow_version %s is not a folder of %s/%s: no shadow until it is",
                    settings.shadow_version,
                    settings.model_repository,
                    catalog.plan_model(),
                )
            if not wanted:
                raise ModelDirError(
                    f"{settings.model_repository}: no <name>/<version>/ folder matches version_policy "
                    f"{settings.version_policy}"
                )
            for path, _ in wanted.values():
                load_manifest(path)
    except ModelDirError as exc:
        print(f"vadv2-serve: error: {exc}", file=sys.stderr)  # noqa: T201
        return 2
    for line in unknown_environment():  # after the model loaded: a failed start stays one line
        log.warning(line)
    signal.signal(signal.SIGTERM, _drained)
    # log_config=None: uvicorn's own loggers go through our handler (JSON lines too).
    uvicorn.run(
        create_app(settings, engine),
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        timeout_graceful_shutdown=30,
        log_config=None,
        timeout_keep_alive=settings.keep_alive_s,
        http=bounded_http(settings),
        # Nothing here reads the client address or scheme, so uvicorn's X-Forwarded-* rewriting
        # would be one more layer on every request for no use.
        proxy_headers=False,
    )
    return 0


def app_factory():
    """For `uvicorn --factory vadv2.service.cli:app_factory` (settings from the environment)."""
    from .app import create_app

    return create_app(Settings())


if __name__ == "__main__":
    raise SystemExit(main())
