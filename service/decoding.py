"""Reading and decoding request bodies without stalling the event loop.

`read_body` enforces the size limit while the body arrives, so a chunked upload (no
Content-Length) is refused after max_body_bytes, not after it has been buffered whole.

Decoding a large body (JSON parse, base64, PNG, pydantic validation, array checks) is CPU work that
holds the GIL: json.loads alone takes ~300 ms on a 16 MB nested-list body and does not let another
thread run meanwhile, so a thread pool would still stall /healthz. Bodies over
inline_decode_bytes therefore go to a small pool of worker processes (`Decoder`); each worker
holds one ModelInfo per input signature of the served versions and the settings, handed over once
by the pool initializer, and each task carries the served versions' routes (a version with a new
signature starts a new pool beside the old one). Small
bodies decode in the server process, where a decode costs less than the hand-over would.

The decoders are plain functions of (body, ..., lineup, settings) that raise InputError (picklable,
so a worker's 4xx reaches the handler intact).
"""

from __future__ import annotations

import asyncio
import json
import logging
import multiprocessing
import os
from collections.abc import Awaitable, Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import TypeVar

from pydantic import TypeAdapter, ValidationError
from starlette.requests import ClientDisconnect, Request

from vadv2.contract.features import InputError

from .engine import ModelInfo
from .errors import ServiceError
from .lineup import Lineup
from .pipeline import PlanJob, decode
from .protocol import PLAN_FORMS, PlanBody, PlanRequest
from .settings import Settings
from .tensors import read_safetensors

log = logging.getLogger("vadv2.service")

SAFETENSORS = "application/x-safetensors"
T = TypeVar("T")
_PLAN_BODY = TypeAdapter(PlanBody)
_worker: tuple[dict[str, ModelInfo], Settings] | None = None  # set in each worker process by _init_worker


class BodyBudget:
    """The bytes of request bodies this process holds at once: read or being read, waiting for a
    decoder or decoding. max_body_bytes bounds one body, not how many arrive together: 40 clients
    each holding 15 MB of a 16 MB body took the server from 191 to 802 MB, the decode queue
    refusing only bodies read whole. A request whose body would take the total over `limit` is refused with 503
    (server-wide, so not the 429 of one client's excess) while it is being read, before the rest of
    it is buffered; its Content-Length is reserved up front, a chunked body as it grows."""

    def __init__(self, limit: int, refusals):
        self.limit, self.held, self.refusals = limit, 0, refusals  # refusals: a counter (.inc())

    def hold(self) -> BodyHold:
        return BodyHold(self)


class BodyHold:
    """One request's share of the BodyBudget; release() gives it back (in a finally)."""

    def __init__(self, budget: BodyBudget):
        self.budget, self.bytes = budget, 0

    def grow(self, size: int) -> None:
        extra = size - self.bytes
        if extra <= 0:
            return
        budget = self.budget
        if budget.held + extra > budget.limit:
            budget.refusals.inc()
            raise ServiceError(
                503,
                "overloaded",
                f"the server holds {budget.held} bytes of request bodies; this one would take it over "
                f"max_buffered_body_bytes ({budget.limit})",
                retry_after=1,
            )
        budget.held += extra
        self.bytes = size

    def release(self) -> None:
        self.budget.held -= self.bytes
        self.bytes = 0


async def read_body(request: Request, limit: int, hold: BodyHold) -> bytes:
    """The whole body, refusing (413) as soon as more than `limit` bytes have arrived, and (503)
    as soon as `hold` cannot grow to what it has declared or sent."""
    length = request.headers.get("content-length", "")
    if length.isascii() and length.isdecimal():  # over `limit` it was refused by its headers
        hold.grow(int(length))
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > limit:
            raise ServiceError(413, "payload_too_large", f"body exceeds the limit of {limit} bytes")
        hold.grow(len(body))
    return bytes(body)


class ClientWatch:
    """Watches for the client going away while a handler awaits a result, once the body has been
    read (the server's next receive() then waits for the disconnect). Set it up before queueing the
    work: work left on the event loop after a job is queued holds the GIL its worker thread needs
    to start the graph."""

    def __init__(self, request: Request | None):
        # None: a gRPC call. Its server cancels the handler when the client goes, which cancels
        # the work too, so there is nothing to watch.
        self.gone = (
            asyncio.ensure_future(request.receive())
            if request is not None
            else asyncio.get_running_loop().create_future()
        )

    async def result(self, work: Awaitable[T], timeout: float | None = None) -> T:
        """`work`'s result. If the client goes away first, `work` is cancelled (a queued plan is
        then dropped by the batcher without being run) and ClientDisconnect raised; after
        `timeout` seconds, the same with TimeoutError."""
        future = asyncio.ensure_future(work)
        timed_out = False

        def cancel(_=None) -> None:
            future.cancel()

        def expire() -> None:
            nonlocal timed_out
            timed_out = True
            future.cancel()

        self.gone.add_done_callback(cancel)
        timer = None if timeout is None else asyncio.get_running_loop().call_later(timeout, expire)
        try:
            return await future
        except asyncio.CancelledError:
            if asyncio.current_task().cancelling():
                raise  # this handler itself was cancelled (shutdown), whatever else happened
            if self.gone.done() and not self.gone.cancelled():
                raise ClientDisconnect() from None
            if timed_out:
                raise TimeoutError(f"no result within {timeout:.1f} s") from None
            raise
        finally:
            self.gone.remove_done_callback(cancel)
            if timer is not None:
                timer.cancel()

    def close(self) -> None:
        self.gone.cancel()


def parse_json(body: bytes | memoryview):
    try:
        return json.loads(bytes(body))
    except RecursionError:
        raise InputError(None, "body nests deeper than the JSON parser allows", 400, "bad_request") from None
    except ValueError as exc:  # bad UTF-8, bad JSON, an integer beyond Python's 4300 digits
        raise InputError(None, f"body is not valid JSON ({exc})", 400, "bad_request") from None


# The members pydantic names in an error's loc besides "list[...]", "dict[...]" and
# "function-before[...]": the /plan forms, the B64Tensor model and the bare scalar types. Named, not
# guessed from their case, so a client's own dict key (a group "Map") stays in the field path.
_UNION_TAGS = frozenset({*PLAN_FORMS, "B64Tensor", "str", "int", "float", "bool"})


def _is_union_tag(part: int | str) -> bool:
    return isinstance(part, str) and (part in _UNION_TAGS or "[" in part)


def validation_error(exc: ValidationError) -> InputError:
    """pydantic's errors -> one InputError naming the field (without union tags); a body that does
    not parse (pydantic's JSON parser, for validate_json) is a 400. Of a union's errors, the one
    that got deepest into the value is reported: a base64 tensor dict missing its dtype says so,
    instead of the list member's "Input should be a valid array"."""
    errors = exc.errors()
    first = errors[0]
    if first["type"] == "json_invalid":
        return InputError(None, f"body is not valid JSON ({first['msg']})", 400, "bad_request")

    def field(error) -> list[str]:
        return [str(p) for p in error["loc"] if not _is_union_tag(p)]

    head = field(first)
    same = [e for e in errors if field(e)[: len(head)] == head]
    best = max(same, key=lambda e: len(field(e)))  # the first of the deepest
    where = ".".join(field(best))
    return InputError(where or None, f"{where}: {best['msg']}" if where else best["msg"])


def tensor_names(info: ModelInfo) -> set[str]:
    """The tensors a safetensors /plan body may carry: the JSON fields that are arrays."""
    groups = {f"{g}_{part}" for g, _ in info.groups for part in ("tokens", "mask")}
    return groups | {
        "scene_tokens",
        "scene_mask",
        "images",
        "navi",
        "ego_state",
        "candidates",
        "previous_plan",
    }


def decode_plan_body(
    body: bytes,
    ctype: str,
    arrival: float,
    name: str | None = None,
    version: str = "",
    *,
    lineup: Lineup,
    settings: Settings,
) -> PlanJob:
    """A /plan body (JSON or safetensors) -> a PlanJob for the version it names (its model_version,
    or `version`: a gRPC call's), or InputError."""
    if ctype == "application/json":
        try:
            # Parsed and validated in one pass by pydantic's own parser: half the time of
            # json.loads then validate_python, and it bounds nesting (200 levels) itself.
            # JSON is UTF-8 on the wire (RFC 8259), which may start with a byte-order mark.
            req = _PLAN_BODY.validate_json(body[3:] if body.startswith(b"\xef\xbb\xbf") else body)
        except ValidationError as exc:
            raise validation_error(exc) from None
        return _decode_for(req, {}, lineup, settings, arrival, name, version)
    if ctype == SAFETENSORS:
        # Any served version's names: a version's own are checked when its groups are read.
        names = set().union(*(tensor_names(i) for vs in lineup.infos.values() for i in vs.values()))
        tensors, metadata = read_safetensors(body, names, max_elements=settings.max_body_bytes)
        fields = {}
        for key, text in metadata.items():
            try:
                fields[key] = json.loads(text)
            except (ValueError, RecursionError):  # ValueError: bad JSON, or over 4300 digits
                fields[key] = text  # plain strings (navi="follow_lane", request_id) need no quoting
            if key == "request_id" and not isinstance(fields[key], str):
                fields[key] = text  # an id is text whatever it looks like: "123" is not the number
        try:
            req = PlanRequest.model_validate(fields)
        except ValidationError as exc:
            raise validation_error(exc) from None
        return _decode_for(req, tensors, lineup, settings, arrival, name, version)
    raise InputError(
        None, f"content-type {ctype!r}; send application/json or {SAFETENSORS}", 415, "unsupported_media_type"
    )


def _decode_for(req, tensors, lineup: Lineup, settings, arrival, name, version) -> PlanJob:
    if version and req.model_version and version != req.model_version:
        raise InputError(
            "model_version",
            f"the body names version {req.model_version!r} and the call {version!r}; name one",
        )
    model, served, info = lineup.pick(name, version or req.model_version)
    job = decode(req, tensors, info, settings, arrival)
    job.model, job.version = model, served
    return job


def _init_worker(specs: dict[str, ModelInfo], settings: Settings) -> None:
    global _worker
    _worker = (specs, settings)


def _in_worker(fn: Callable, routes: tuple, args: tuple):
    specs, settings = _worker
    return fn(*args, lineup=Lineup.from_routes(routes, specs), settings=settings)


class Decoder:
    """Runs a decoder on a body: in this process for small bodies, else in a worker process. At
    most max_decode_queue large bodies wait or decode at once (each holds up to max_body_bytes);
    beyond that the request is refused with 429."""

    def __init__(self, specs: dict[str, ModelInfo], settings: Settings):
        """`specs`: one ModelInfo per input signature the workers decode for."""
        self.specs, self.settings = specs, settings
        self.pending = 0
        self.pool = self._start()

    def _start(self) -> ProcessPoolExecutor:
        # spawn: forking a process that runs onnxruntime threads is unsafe.
        return ProcessPoolExecutor(
            self.settings.decode_workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(self.specs, self.settings),
        )

    def warm_up(self) -> None:
        """Starts every worker now (each submit while the others are busy starts one), so the first
        large request does not pay for interpreter start-up."""
        for future in [self.pool.submit(os.getpid) for _ in range(self.settings.decode_workers)]:
            future.result(timeout=120)

    def inline(self, body: bytes) -> bool:
        """Whether `body` is small enough to decode in the server process."""
        return len(body) <= self.settings.inline_decode_bytes

    async def in_worker(self, fn: Callable[..., T], lineup: Lineup, body: bytes, *args) -> T:
        """fn(body, *args, lineup=, settings=) in a worker; `lineup`'s signatures must be among
        this pool's specs."""
        if self.pending >= self.settings.max_decode_queue:
            raise ServiceError(
                429, "overloaded", f"{self.pending} large bodies are already decoding", retry_after=1
            )
        self.pending += 1
        try:
            # A worker that dies (killed for memory, say) breaks the pool and every decode in it:
            # the first request to see that restarts the pool, and each one tries once more on the
            # new pool (it was a 500 with two tracebacks). Twice broken is a 503.
            for _ in range(2):
                pool = self.pool
                try:
                    return await asyncio.wrap_future(
                        pool.submit(_in_worker, fn, lineup.routes(), (body, *args))
                    )
                except BrokenProcessPool:
                    if pool is self.pool:  # not restarted yet by another request
                        log.error("a decode worker died; restarting the decode pool")
                        pool.shutdown(wait=False, cancel_futures=True)
                        self.pool = self._start()
            raise ServiceError(
                503, "unavailable", "the decode workers died twice while decoding this body", retry_after=1
            )
        finally:
            self.pending -= 1

    def close(self) -> None:
        """Idempotent: snapshots that shared this pool may each close it."""
        self.pool.shutdown(wait=True, cancel_futures=True)
