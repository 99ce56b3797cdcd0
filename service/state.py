"""What the lifespan creates and every route reaches through `get_state`: settings, metrics, the
engine, the decoder and the batcher, and the one path /plan and v2 share from admission to the
scored rows."""

from __future__ import annotations

import asyncio
import logging
import math
import time
from typing import Annotated

from fastapi import Depends, Request

from vadv2.contract.features import InputError

from .batcher import Batcher, DeadlineExceeded, Overloaded, Pending
from .decoding import BodyBudget, ClientWatch, Decoder, read_body
from .engine import Engine
from .errors import ServiceError
from .metrics import Metrics
from .pipeline import PlanJob
from .protocol import PlanResponse
from .response import encode
from .settings import Settings

log = logging.getLogger("vadv2.service")


class State:
    """Everything the lifespan creates: the routes reach it through `get_state`."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.metrics = Metrics()
        self.engine: Engine | None = None
        self.decoder: Decoder | None = None
        self.batcher: Batcher | None = None
        self.bodies = BodyBudget(
            settings.max_buffered_body_bytes, self.metrics.rejections.labels("body_budget")
        )
        self.ready = False
        self.startup_seconds = 0.0

    def on_batch(self, batch: list[Pending], started: float) -> None:
        m = self.metrics
        m.batch_size.observe(len(batch))
        job = batch[0].job
        m.inference.labels("planner").observe(job.timings.get("planner_ms", 0.0) / 1000.0)
        if any(p.job.images is not None for p in batch):
            m.inference.labels("encoder").observe(
                max(p.job.timings.get("encoder_ms", 0.0) for p in batch) / 1000.0
            )
        for p in batch:
            m.queue_wait.observe(max(started - p.job.arrival - p.job.decode_ms / 1000.0, 0.0))

    async def decode(self, source: Request | bytes, decoder, *args):
        """**decode** -> admit -> submit -> wait -> encode: 503 until ready, the body (an HTTP
        request's, read within its limit, or a gRPC message's bytes) held in the body budget,
        `decoder(body, *args, info=, settings=)` run off the event loop, InputError as 4xx."""
        if not self.ready:
            raise ServiceError(503, "not_ready", "model is loading or shutting down", retry_after=1)
        request = source if isinstance(source, Request) else None
        hold = self.bodies.hold()
        try:
            if request is None:
                body = source
                hold.grow(len(body))
            else:
                body = await read_body(request, self.settings.max_body_bytes, hold)
            if self.decoder.inline(body):  # synchronous: nothing to race a disconnect against
                return decoder(body, *args, info=self.decoder.info, settings=self.settings)
            watch = ClientWatch(request)
            try:
                return await watch.result(self.decoder.in_worker(decoder, body, *args))
            finally:
                watch.close()
        except InputError as exc:
            raise ServiceError.from_input(exc) from None
        finally:
            hold.release()

    async def run(self, request: Request | None, jobs: list[PlanJob], field: str) -> list[tuple[dict, float]]:
        """decode -> **admit -> submit -> wait** -> encode: the steps /plan, HTTP v2 and gRPC share,
        so all refuse alike (`request` None: a gRPC call, which its server cancels if the client
        goes). Admission refuses now (429) what would expire in the queue; a full queue is 429
        with none of the jobs left queued; a missed deadline 504; non-finite scores 422 on `field`.
        Returns (row, started) per job."""
        wait, deadline = self.batcher.finish_estimate_s(), min(j.deadline for j in jobs)
        # Refused now rather than let in to miss: a refused request costs a retry, a late one a 504
        # after the whole deadline. Nothing is awaited between this check and the submits below, so
        # no other request is admitted on the same estimate.
        if not self.batcher.admits(len(jobs), deadline):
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
                futures.append(self.batcher.submit(job))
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
            self.metrics.queue_depth.set(self.batcher.depth())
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
        return results

    def answer(self, job: PlanJob, row: dict, started: float) -> PlanResponse:
        """decode -> admit -> submit -> wait -> **encode**: a /plan job's response (over HTTP or
        gRPC), its decision counted and logged with the request id."""
        response = encode(job, row, self.engine.info, started)
        self.metrics.decisions.labels(response.decision.use).inc()
        log.info(
            "plan",
            extra={
                "request_id": job.request_id,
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
