"""Micro-batching: a bounded queue in front of one worker thread that owns the engine.

HTTP handlers ask `admits` whether a job would be computed in time, `submit` it and await its
future; a job that would not, or a full queue, is refused at once (the handler answers 429 with
Retry-After), so waiting is bounded by the deadline and the queue size. The worker `collect`s a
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

# The time a row takes is the 90th percentile of the last 128 measured. A mean let requests in
# whose wait then outran it: on 2 shared cores the time per row swings by 2x within seconds (the
# HTTP side and other processes take a core), and a queued request waits through the slow rows as
# well as the fast ones. 128 rows (20-30 s at saturation on 2 cores) keep the last slow spell in
# the window; a replay of measured row times missed several times more deadlines with 64.
ROW_WINDOW = 128
ROW_PERCENTILE = 0.9
# Admission lets in what that estimate finishes within 1 / 1.5 of the time left to the deadline;
# the rest is for the machine slowing down while the request waits. At 2x and 4x the saturation
# rate, the mean with a margin of 1.2 let 9-17 % of admitted requests miss their deadline; the
# replay put this percentile at 2-3 % with 1.2 and under 0.1 % with 1.5. Throughput is the same
# (under overload the queue never runs dry), only the queue is shorter.
ADMISSION_MARGIN = 1.5


class Overloaded(RuntimeError):
    """The queue is full."""


class DeadlineExceeded(RuntimeError):
    """The job's deadline passed before it ran."""


@dataclass
class Pending:
    job: PlanJob
    future: asyncio.Future
    loop: asyncio.AbstractEventLoop
    queued: float = 0.0  # time.monotonic() when submitted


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
    # and never be corrected); a batch of one is run as it is. No margin on run_s: it is a high
    # percentile already, and a job expired here that would have made it is a 504 for nothing.
    if len(batch) > 1:
        finish = now() + run_s * len(batch)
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
        # The time one row (request) occupies the worker (ROW_PERCENTILE of the last ROW_WINDOW),
        # for admission, expiry and Retry-After. Per row, not per batch: with batching on, a batch
        # of 8 took 0.94 s against ~0.1 s for one, and a per-batch figure let requests in that
        # missed their deadlines by up to 1 s. A batch is timed from when the worker could have
        # started it (the previous batch's end, or its first job's arrival in the queue if later)
        # to its end, so the worker's time between batches is counted: under load it waits there
        # for the GIL the HTTP side holds (timing only the graph underestimated by ~20 %, and
        # a fixed 5 ms for "back to back" missed the 1 in 10 gaps that were longer).
        self.row_seconds = 0.05
        self._rows: deque[float] = deque(maxlen=ROW_WINDOW)
        self._last_batch_end = 0.0
        self._batch_started = 0.0

    def start(self) -> None:
        self._thread.start()

    def seed(self, other: Batcher) -> None:
        """Starts from `other`'s row times (the version this one replaces, on this machine).
        Alone, its first rows would be the whole window: they run beside the old version's last
        ones, two graphs on the cores at once, and at p90 of a few such rows admission refused
        requests it could have served."""
        self._rows.extend(other._rows)
        self.row_seconds = other.row_seconds

    def running(self) -> bool:
        return self._thread.is_alive() and not self._stop.is_set()

    def depth(self) -> int:
        return self.queued() + self.in_flight

    def queued(self) -> int:
        return self.queue.qsize() + len(self.carry)

    def finish_estimate_s(self, rows: int = 0) -> float:
        """Seconds until `rows` more jobs submitted now would have been computed (0: until the queue
        has drained): the batch in flight finishing, then the queued jobs and these in batches of
        at most max_batch_size. A job waits for its whole batch, which takes its rows' time
        together, so a batched job is counted at its batch's size, not at one row."""
        row = self.row_seconds
        in_flight = (
            max(self._batch_started + self.in_flight * row - time.monotonic(), 0.0) if self.in_flight else 0.0
        )
        queued = self.queued() + rows
        return in_flight + math.ceil(queued / self.max_batch_size) * min(queued, self.max_batch_size) * row

    def admits(self, rows: int, deadline: float) -> bool:
        """Whether `rows` more jobs submitted now would be computed before `deadline` (a
        time.monotonic()), with ADMISSION_MARGIN to spare. With nothing queued, always: such a
        job waits for at most the batch in flight, and a server that is not overloaded must not
        refuse."""
        if not self.queued():
            return True
        return time.monotonic() + ADMISSION_MARGIN * self.finish_estimate_s(rows) <= deadline

    def submit(self, job: PlanJob) -> asyncio.Future:
        loop = asyncio.get_running_loop()
        future = loop.create_future()
        try:
            self.queue.put_nowait(Pending(job, future, loop, time.monotonic()))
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
                could_start = max(self._last_batch_end, min(p.queued for p in batch))
                self._rows.append((end - could_start) / len(batch))
                ranked = sorted(self._rows)
                self.row_seconds = ranked[math.ceil(ROW_PERCENTILE * len(ranked)) - 1]
                self._last_batch_end = end
                if self.on_batch:
                    self.on_batch(batch, started)
            finally:
                self.in_flight = 0
