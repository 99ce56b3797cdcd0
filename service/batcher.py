"""Micro-batching: a bounded queue in front of one worker thread that owns the engine.

HTTP handlers `submit` a job and await its future; a full queue refuses at once (the handler
answers 429 with Retry-After), so waiting is bounded by the queue size. The worker `collect`s a
batch: the first job, then whatever compatible jobs arrive within max_queue_delay, up to
max_batch_size; jobs past their deadline, or too close to it to be computed in their batch
(measured per row, `row_seconds`), are taken out and answered 504 without being run, and jobs
whose client went away (the handler cancelled their future) are dropped without being run.
"""

from __future__ import annotations

import asyncio
import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from .engine import Engine
from .pipeline import PlanJob, run_batch

log = logging.getLogger("vadv2.service")


class Overloaded(RuntimeError):
    """The queue is full."""


class DeadlineExceeded(RuntimeError):
    """The job's deadline passed before it ran."""


@dataclass
class Pending:
    job: PlanJob
    future: asyncio.Future
    loop: asyncio.AbstractEventLoop


def collect(
    q: queue.Queue,
    carry: deque,
    max_size: int,
    max_delay_s: float,
    now: Callable[[], float] = time.monotonic,
    block_s: float = 0.1,
    on_dropped: Callable[[Pending], None] | None = None,
    run_s: float = 0.0,
) -> tuple[list[Pending], list[Pending]]:
    """Take one batch from `carry` (jobs held back from the last batch) then the queue.

    Returns (batch, expired); expired are the jobs whose deadline has passed, and those whose
    deadline comes before the batch they are in would be computed (`run_s`: the time one row
    takes), so a 504 goes back at once instead of after the work. Jobs whose future is already done (cancelled by a handler whose client
    disconnected) are dropped; they are in neither list. All jobs in a batch have the same number of candidates K, so their
    outputs have one shape; a job with another K is held in `carry` for the next batch. Returns
    ([], []) if nothing arrives within `block_s`."""
    batch: list[Pending] = []
    expired: list[Pending] = []
    held: list[Pending] = []

    def take(p: Pending) -> None:
        # Read from this thread without the loop's lock: at worst a job cancelled this instant runs.
        if p.future.done():
            if on_dropped is not None:
                on_dropped(p)
        elif p.job.deadline <= now():
            expired.append(p)
        elif not batch or p.job.num_candidates == batch[0].job.num_candidates:
            batch.append(p)
        else:
            held.append(p)

    while carry and len(batch) < max_size:
        take(carry.popleft())
    if not batch:
        try:
            take(q.get(timeout=block_s))
        except queue.Empty:
            carry.extendleft(reversed(held))
            return [], expired
    close = now() + max_delay_s
    while len(batch) < max_size:
        remaining = close - now()
        try:
            p = q.get_nowait() if remaining <= 0 else q.get(timeout=remaining)
        except queue.Empty:
            break
        take(p)
        if remaining <= 0 and q.empty():
            break
    carry.extendleft(reversed(held))
    # A batch takes its rows' time together: a job that would miss its deadline in this one is
    # answered now rather than computed and then refused. The job with the latest deadline always
    # runs, so the estimate keeps being measured (one too long would otherwise expire every job
    # and never be corrected); a batch of one is run as it is.
    if len(batch) > 1:
        finish = now() + 1.2 * run_s * len(batch)  # 1.2: the margin admission allows too
        keep = max(batch, key=lambda p: p.job.deadline)
        expired += [p for p in batch if p is not keep and p.job.deadline < finish]
        batch = [p for p in batch if p is keep or p.job.deadline >= finish]
    return batch, expired


class Batcher:
    def __init__(
        self,
        engine: Engine,
        max_batch_size: int,
        max_queue_delay_ms: float,
        max_queue_size: int,
        on_batch: Callable[[list[Pending], float], None] | None = None,
        on_expired: Callable[[Pending], None] | None = None,
        on_dropped: Callable[[Pending], None] | None = None,
    ):
        self.engine = engine
        self.max_batch_size = max_batch_size
        self.max_delay_s = max_queue_delay_ms / 1000.0
        self.queue: queue.Queue = queue.Queue(maxsize=max_queue_size)
        self.carry: deque = deque()
        self.on_batch = on_batch
        self.on_expired = on_expired
        self.on_dropped = on_dropped
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="vadv2-batcher", daemon=True)
        self.in_flight = 0
        # Running average of the time one row (request) occupies the worker, for admission, expiry
        # and Retry-After. Per row, not per batch: with batching on, a batch of 8 took 0.94 s
        # against ~0.1 s for one, and a per-batch average let requests in that missed their
        # deadlines by up to 1 s. Back-to-back batches are timed end to end, so the HTTP work that
        # shares the cores with inference under load is counted (the graph alone underestimated
        # by ~20 %).
        self.row_seconds = 0.05
        self._last_batch_end = 0.0
        self._batch_started = 0.0

    def start(self) -> None:
        self._thread.start()

    def depth(self) -> int:
        return self.queue.qsize() + len(self.carry) + self.in_flight

    def finish_estimate_s(self, rows: int = 0) -> float:
        """Seconds until `rows` more jobs submitted now would have been computed (0: until the queue
        has drained): the batch in flight finishing, then the queued jobs and these in batches of
        at most max_batch_size. A job waits for its whole batch, which takes its rows' time
        together, so a batched job is counted at its batch's size, not at one row."""
        row = self.row_seconds
        in_flight = (
            max(self._batch_started + self.in_flight * row - time.monotonic(), 0.0) if self.in_flight else 0.0
        )
        queued = self.queue.qsize() + len(self.carry) + rows
        return in_flight + math.ceil(queued / self.max_batch_size) * min(queued, self.max_batch_size) * row

    def submit(self, job: PlanJob) -> asyncio.Future:
        loop = asyncio.get_running_loop()
        future = loop.create_future()
        try:
            self.queue.put_nowait(Pending(job, future, loop))
        except queue.Full:
            raise Overloaded(f"queue full ({self.queue.maxsize} requests waiting)") from None
        return future

    def drain(self, timeout_s: float) -> None:
        """Stop after every queued job has been answered (graceful shutdown), or after timeout."""
        end = time.monotonic() + timeout_s
        while self.depth() and time.monotonic() < end:
            time.sleep(0.01)
        self._stop.set()
        self._thread.join(timeout=max(end - time.monotonic(), 0.1))

    @staticmethod
    def _resolve(p: Pending, result=None, error: BaseException | None = None) -> None:
        def settle() -> None:
            if p.future.done():  # the client went away and the handler was cancelled
                return
            if error is not None:
                p.future.set_exception(error)
            else:
                p.future.set_result(result)

        p.loop.call_soon_threadsafe(settle)

    def _run(self) -> None:
        while not self._stop.is_set():
            batch, expired = collect(
                self.queue,
                self.carry,
                self.max_batch_size,
                self.max_delay_s,
                on_dropped=self.on_dropped,
                run_s=self.row_seconds,
            )
            for p in expired:
                if self.on_expired:
                    self.on_expired(p)
                self._resolve(
                    p,
                    error=DeadlineExceeded(
                        "the deadline passed while queued, or would before the plan is computed; "
                        "the request was not run"
                    ),
                )
            if not batch:
                continue
            started = self._batch_started = time.monotonic()
            self.in_flight = len(batch)
            try:
                rows = run_batch(self.engine, [p.job for p in batch])
            except Exception as exc:  # reported per request as a 500; the worker keeps serving
                log.exception("batch of %d failed", len(batch))
                for p in batch:
                    self._resolve(p, error=exc)
            else:
                for p, row in zip(batch, rows, strict=True):
                    self._resolve(p, (row, started))
                end = time.monotonic()
                busy = started - self._last_batch_end < 0.005  # straight from one batch to this
                span = end - (self._last_batch_end if busy else started)
                self.row_seconds = 0.9 * self.row_seconds + 0.1 * span / len(batch)
                self._last_batch_end = end
                if self.on_batch:
                    self.on_batch(batch, started)
            finally:
                self.in_flight = 0
