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
    the request line and headers (one 80 MB header line in 8 s took the server's RSS from 206 to
    356 MB, and ten such connections would take GBs): past max_header_bytes the answer is 431 and
    the connection is closed."""
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    header_timeout_s, body_timeout_s = settings.header_timeout_s, settings.body_timeout_s
    too_large = headers_too_large(settings.max_header_bytes)

    class BoundedHttpToolsProtocol(HttpToolsProtocol):
        _read_timer: asyncio.TimerHandle | None = None
        # Bytes received since the current request began while its headers are incomplete (before
        # the first request too); a chunk that completes the headers is not counted, so a body
        # arriving in the same read is never mistaken for headers.
        _in_headers = True
        _header_bytes = 0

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
            super().data_received(data)
            if self._in_headers and not self.transport.is_closing():
                self._header_bytes += len(data)
                if self._header_bytes > settings.max_header_bytes:
                    log.info("refusing request headers over max_header_bytes", extra={"client": self.client})
                    self.transport.write(too_large)
                    self.transport.close()

        def on_message_begin(self) -> None:
            super().on_message_begin()
            self._in_headers, self._header_bytes = True, 0
            self._arm(header_timeout_s)

        def on_headers_complete(self) -> None:
            self._in_headers = False
            super().on_headers_complete()
            self._arm(body_timeout_s)

        def on_message_complete(self) -> None:
            super().on_message_complete()
            self._disarm()

    return BoundedHttpToolsProtocol


def headers_too_large(limit: int) -> bytes:
    """The whole 431 response, in the error envelope: the app never saw the request, so it is
    written on the connection by the protocol."""
    body = (
        ErrorEnvelope(
            error=ErrorBody(
                code=431,
                type="headers_too_large",
                message=f"the request line and headers exceed max_header_bytes ({limit} bytes)",
            )
        )
        .model_dump_json()
        .encode()
    )
    head = (
        "HTTP/1.1 431 Request Header Fields Too Large\r\ncontent-type: application/json\r\n"
        f"content-length: {len(body)}\r\nconnection: close\r\n\r\n"
    )
    return head.encode() + body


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
        parser.add_argument(
            f"--{name.replace('_', '-')}",
            dest=name,
            default=None,
            help=f"{info.description} (default {default}; env VADV2_{name.upper()})",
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
    for line in unknown_environment():
        log.warning(line)
    import uvicorn

    from .app import create_app
    from .engine import Engine, ModelDirError

    # Loaded here, not in the lifespan: a bad model directory is one line and status 2, as a
    # missing one is, instead of a traceback in uvicorn's lifespan log.
    try:
        engine = Engine.from_settings(settings)
    except ModelDirError as exc:
        print(f"vadv2-serve: error: {exc}", file=sys.stderr)  # noqa: T201
        return 2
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
