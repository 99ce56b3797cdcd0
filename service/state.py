"""What the lifespan creates and every route reaches through `get_state`: settings, metrics, the
catalog of served versions (each with its engine and batcher, and the decode pool that knows
them), the shadow comparison, and the one path /plan and v2 share from admission to the scored
rows."""

from __future__ import annotations

import asyncio
import contextvars
import logging
import math
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Annotated

from fastapi import Depends, Request

from vadv2.contract.features import InputError

from .batcher import Batcher, DeadlineExceeded, Overloaded, Pending
from .decoding import BodyBudget, ClientWatch, read_body
from .engine import Engine
from .errors import ServiceError
from .metrics import Metrics
from .pipeline import PlanJob
from .protocol import PlanResponse
from .response import encode
from .settings import Settings
from .shadow import Shadow
from .versions import Catalog, Served, Snapshot

log = logging.getLogger("vadv2.service")
# The version that answered the request this task serves, for the request-duration label.
SERVED_VERSION: contextvars.ContextVar[str] = contextvars.ContextVar("vadv2_served_version", default="")


class State:
    """Everything the lifespan creates: the routes reach it through `get_state`."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.metrics = Metrics()
        self.catalog = Catalog(settings, self.make_batcher, self.on_change)
        self.shadow = Shadow(self.metrics, settings.max_shadow_queue)
        self.bodies = BodyBudget(
            settings.max_buffered_body_bytes, self.metrics.rejections.labels("body_budget")
        )
        self.ready = False
        self.startup_seconds = 0.0

    def make_batcher(self, engine: Engine) -> Batcher:
        s = self.settings
        return Batcher(
            engine,
            s.max_batch_size,
            s.max_queue_delay_ms,
            s.max_queue_size,
            on_batch=self.on_batch,
            on_expired=self.on_expired,
            on_dropped=self.on_dropped,
        )

    def on_change(self, snap: Snapshot) -> None:
        """A new set of versions is serving: the loaded-model gauge follows it."""
        gauge = self.metrics.model_loaded
        gauge.clear()
        for served in snap.served.values():
            info, engine = served.info, served.engine
            gauge.labels(
                info.name, info.version, info.checksum, engine.planner_variant, engine.provider, served.role
            ).set(1)

    def on_batch(self, batch: list[Pending], started: float) -> None:
        m = self.metrics
        m.batch_size.observe(len(batch))
        job = batch[0].job
        m.inference.labels("planner", job.version).observe(job.timings.get("planner_ms", 0.0) / 1000.0)
        if any(p.job.images is not None for p in batch):
            m.inference.labels("encoder", job.version).observe(
                max(p.job.timings.get("encoder_ms", 0.0) for p in batch) / 1000.0
            )
        for p in batch:
            m.queue_wait.observe(max(started - p.job.arrival - p.job.decode_ms / 1000.0, 0.0))

    @contextmanager
    def hold(self) -> Iterator[Snapshot]:
        """The versions serving now, held for one request: a swap retires none of them until the
        request is answered. 503 until ready."""
        snap = self.catalog.acquire() if self.ready else None
        if snap is None:
            raise ServiceError(503, "not_ready", "model is loading or shutting down", retry_after=1)
        try:
            yield snap
        finally:
            self.catalog.release(snap)

    def queue_depth(self) -> int:
        snap = self.catalog.current
        return sum(s.batcher.depth() for s in snap.served.values()) if snap is not None else 0

    async def decode(self, source: Request | bytes, snap: Snapshot, decoder, *args):
        """**decode** -> admit -> submit -> wait -> encode: the body (an HTTP request's, read
        within its limit, or a gRPC message's bytes) held in the body budget, `decoder(body,
        *args, lineup=, settings=)` run off the event loop for the versions of `snap`, InputError
        as 4xx."""
        request = source if isinstance(source, Request) else None
        hold = self.bodies.hold()
        try:
            if request is None:
                body = source
                hold.grow(len(body))
            else:
                body = await read_body(request, self.settings.max_body_bytes, hold)
            if snap.decoder.inline(body):  # synchronous: nothing to race a disconnect against
                return decoder(body, *args, lineup=snap.lineup, settings=self.settings)
            watch = ClientWatch(request)
            try:
                return await watch.result(snap.decoder.in_worker(decoder, snap.lineup, body, *args))
            finally:
                watch.close()
        except InputError as exc:
            raise ServiceError.from_input(exc) from None
        finally:
            hold.release()

    async def run(
        self, request: Request | None, snap: Snapshot, jobs: list[PlanJob], field: str
    ) -> list[tuple[dict, float]]:
        """decode -> **admit -> submit -> wait** -> encode: the steps /plan, HTTP v2 and gRPC share,
        so all refuse alike (`request` None: a gRPC call, which its server cancels if the client
        goes), on the version the jobs were decoded for. Admission refuses now (429) what would
        expire in the queue; a full queue is 429 with none of the jobs left queued; a missed
        deadline 504; non-finite scores 422 on `field`. Returns (row, started) per job; the
        shadow version, if one is set, is offered each job after."""
        served = snap.get(jobs[0].model, jobs[0].version)
        SERVED_VERSION.set(served.info.version)
        batcher = served.batcher
        wait, deadline = batcher.finish_estimate_s(), min(j.deadline for j in jobs)
        # Refused now rather than let in to miss: a refused request costs a retry, a late one a 504
        # after the whole deadline. Nothing is awaited between this check and the submits below, so
        # no other request is admitted on the same estimate.
        if not batcher.admits(len(jobs), deadline):
            self.metrics.rejections.labels("would_miss_deadline").inc()
            raise ServiceError(
                429,
                "overloaded",
                f"estimated queue wait {wait * 1000:.0f} ms would miss the deadline",
                retry_after=wait,
            )
        watch = ClientWatch(request)
        futures = []
        try:
            for job in jobs:
                futures.append(batcher.submit(job))
            results = await watch.result(
                asyncio.gather(*futures), timeout=max(deadline - time.monotonic(), 0) + 5.0
            )
        except Overloaded as exc:
            self.metrics.rejections.labels("queue_full").inc()
            raise ServiceError(429, "overloaded", str(exc), retry_after=wait) from None
        except (DeadlineExceeded, TimeoutError) as exc:
            raise ServiceError(504, "deadline_exceeded", str(exc) or "deadline exceeded") from None
        finally:
            watch.close()
            # Rows left unanswered (the queue refused a later one, or a neighbour failed) are
            # dropped by the batcher, not run for nothing.
            for f in futures:
                f.cancel()
            self.metrics.queue_depth.set(self.queue_depth())
        if time.monotonic() > deadline:
            self.metrics.rejections.labels("deadline").inc()
            raise ServiceError(504, "deadline_exceeded", "the plan was computed after the request's deadline")
        for row, _ in results:
            # A sum of probabilities is finite exactly when every one is (they lie in [0, 1]).
            if not math.isfinite(
                float(row["probabilities"].sum()) + float(row["candidate_probabilities"].sum())
            ):
                raise ServiceError(
                    422, "validation_error", "the inputs drove the planner to non-finite scores", field
                )
        # Only the primary's answers are compared: requests that name an older version would not
        # say what moving the default would change.
        if snap.shadow is not None and served is snap.default(served.info.name):
            loop = asyncio.get_running_loop()
            for job, (row, started) in zip(jobs, results, strict=True):
                # After the answer is on its way: the handler sends it before this runs.
                self.catalog.hold(snap)
                loop.call_soon(self._offer_shadow, snap, served, job, row, started)
        return results

    def _offer_shadow(self, snap: Snapshot, served: Served, job: PlanJob, row: dict, started: float) -> None:
        try:
            future = self.shadow.offer(snap, served, job, row, started)
        except Exception:  # the shadow must never cost the primary anything
            log.exception("shadow offer failed")
            future = None
        if future is None:
            self.catalog.release(snap)
        else:
            future.add_done_callback(lambda _: self.catalog.release(snap))

    def answer(self, snap: Snapshot, job: PlanJob, row: dict, started: float) -> PlanResponse:
        """decode -> admit -> submit -> wait -> **encode**: a /plan job's response (over HTTP or
        gRPC), its decision counted and logged with the request id and version."""
        info = snap.get(job.model, job.version).info
        response = encode(job, row, info, started)
        self.metrics.decisions.labels(response.decision.use, info.version).inc()
        log.info(
            "plan",
            extra={
                "request_id": job.request_id,
                "model_version": info.version,
                "decision": response.decision.use,
                "top1": response.confidence.top1,
                "total_ms": round(response.timings.total_ms, 2),
                "batch_size": response.timings.batch_size,
            },
        )
        return response

    def on_expired(self, _: Pending) -> None:
        self.metrics.rejections.labels("deadline").inc()

    def on_dropped(self, _: Pending) -> None:
        self.metrics.rejections.labels("client_gone").inc()


def get_state(request: Request) -> State:
    return request.app.state.vadv2


async def _state(request: Request) -> State:
    # async: FastAPI runs a plain-function dependency in its thread pool, a hop per request.
    return get_state(request)


StateDep = Annotated[State, Depends(_state)]
