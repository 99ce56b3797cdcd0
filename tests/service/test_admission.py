"""Admission (`Batcher.admits`, which /plan, v2 and gRPC answer with 429) against the real batcher
worker and an engine whose runs take known times: a burst beyond what the deadline allows is refused
up front and every job let in is answered before its deadline; with nothing queued a job is always
let in. The engine sleeps, so a loaded machine hardly stretches its times, and the deadlines leave
hundreds of ms beyond what the batcher's own work needs."""

from __future__ import annotations

import asyncio
import time
from types import SimpleNamespace

import numpy as np
import pytest

from vadv2.service.batcher import Batcher
from vadv2.service.pipeline import PlanJob


class TimedEngine:
    """The planner's boundary: each run takes the next of `row_times` per row (the last repeats)."""

    def __init__(self, row_times: list[float]):
        self.row_times = list(row_times)
        self.info = SimpleNamespace(groups=[])  # a scene-less job: run_batch feeds navi/ego/candidates

    def run_planner(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        rows = len(feeds["navi"])
        row_s = self.row_times.pop(0) if len(self.row_times) > 1 else self.row_times[0]
        time.sleep(row_s * rows)
        return {"probabilities": np.full((rows, 4), 0.25, np.float32)}


def job(deadline: float) -> PlanJob:
    return PlanJob(
        request_id="r",
        navi=np.eye(6, dtype=np.float32)[0],
        ego_state=np.zeros(5, np.float32),
        candidates=np.zeros((0, 6, 2), np.float32),
        scene={},  # the engine has no scene groups
        images=None,
        top_k=1,
        threshold=0.15,
        return_distribution=False,
        rule_filter=False,
        arrival=time.monotonic(),
        deadline=deadline,
    )


@pytest.fixture
def batcher_with():
    started: list[Batcher] = []

    def make(engine: TimedEngine, **kwargs) -> Batcher:
        b = Batcher(engine, max_batch_size=1, max_queue_delay_ms=0, max_queue_size=1000, **kwargs)
        b.start()
        started.append(b)
        return b

    yield make
    for b in started:
        b.drain(5.0)


async def burst(batcher: Batcher, n: int, deadline_s: float) -> tuple[int, int, list[float]]:
    """n jobs at once, each admitted or refused as State.run does; returns (admitted, refused, how
    late each admitted one was answered: < 0 is in time)."""
    deadline = time.monotonic() + deadline_s
    futures, refused = [], 0
    for _ in range(n):
        if batcher.admits(1, deadline):
            futures.append(batcher.submit(job(deadline)))
        else:
            refused += 1
    lateness: list[float] = []
    for f in futures:
        f.add_done_callback(lambda _: lateness.append(time.monotonic() - deadline))
    await asyncio.gather(*futures, return_exceptions=True)  # a 504 shows as late
    return len(futures), refused, lateness


def test_a_burst_is_refused_up_front_beyond_what_the_deadline_allows_and_the_rest_meet_it(batcher_with):
    """The worker spends 0.03 s between batches besides each 0.05 s run (here a slow on_batch; under
    load, waiting for the GIL the HTTP side holds). Timing only the runs let in twice what a 1.5 s
    deadline allows, and the last of them were answered ~0.5 s late."""
    batcher = batcher_with(TimedEngine([0.05]), on_batch=lambda *_: time.sleep(0.03))

    async def scenario():
        await burst(batcher, 10, deadline_s=30.0)  # back to back, so the estimate is measured under load
        return await burst(batcher, 60, deadline_s=1.5)

    admitted, refused, lateness = asyncio.run(scenario())
    assert admitted >= 5 and refused >= 40, (admitted, refused)
    assert max(lateness) < 0, lateness


def test_a_slow_spell_in_the_recent_past_is_planned_for(batcher_with):
    """Rows that took 0.1 s, then 0.02 s, then 0.1 s again: a burst that comes as the slow spell
    returns is admitted on the slow rows' time, not on the average (which let in twice too many)."""
    batcher = batcher_with(TimedEngine([0.1] * 10 + [0.02] * 10 + [0.1]))

    async def scenario():
        await burst(batcher, 20, deadline_s=30.0)
        return await burst(batcher, 60, deadline_s=1.5)

    admitted, refused, lateness = asyncio.run(scenario())
    assert admitted >= 4 and refused >= 40, (admitted, refused)
    assert max(lateness) < 0, lateness


def test_with_nothing_queued_a_job_is_admitted_however_short_its_deadline(batcher_with):
    """One client at a time is never refused: not when idle, nor while its own last job is still
    finishing; only a job behind a queued one is held to the estimate."""
    # The fourth run is long: the job queued behind it must still be queued when admission is
    # asked, however long this loaded machine keeps the test's thread from running.
    batcher = batcher_with(TimedEngine([0.3, 0.3, 0.3, 3.0]))

    async def scenario():
        for _ in range(3):
            assert batcher.admits(1, time.monotonic() + 0.01)  # shorter than a row: still admitted
            await batcher.submit(job(time.monotonic() + 30.0))
        running = batcher.submit(job(time.monotonic() + 30.0))
        # Until the worker has taken it: in_flight alone may still count the job before it.
        while batcher.queued() or not batcher.in_flight:
            await asyncio.sleep(0.005)
        in_flight_admits = batcher.admits(1, time.monotonic() + 0.01)
        queued = batcher.submit(job(time.monotonic() + 30.0))
        behind_queued_admits = batcher.admits(1, time.monotonic() + 0.01)
        await asyncio.gather(running, queued)
        return in_flight_admits, behind_queued_admits

    in_flight_admits, behind_queued_admits = asyncio.run(scenario())
    assert in_flight_admits, "refused behind a job in flight"
    assert not behind_queued_admits, "admitted behind a queued job"


def test_a_new_version_starts_from_the_row_times_of_the_one_it_replaces(batcher_with):
    """A swapped-in version's first rows run beside the old version's last ones (2x slower on a
    shared CPU): alone in its window they would set its p90 and refuse a burst it can serve."""
    old = batcher_with(TimedEngine([0.01]))
    asyncio.run(burst(old, 40, deadline_s=30.0))
    new = batcher_with(TimedEngine([0.2, 0.2, 0.01]))
    new.seed(old)

    async def scenario():
        await burst(new, 2, deadline_s=30.0)  # the two slow first rows
        return await burst(new, 20, deadline_s=1.0)

    admitted, refused, lateness = asyncio.run(scenario())
    assert refused == 0 and max(lateness) < 0, (admitted, refused, lateness)
    fresh = batcher_with(TimedEngine([0.2, 0.2, 0.01]))
    asyncio.run(burst(fresh, 2, deadline_s=30.0))
    # What the seed prevents: unseeded, the two slow rows are the p90 a queue would be judged by.
    assert fresh.row_seconds >= 0.15 and new.row_seconds < 0.05, (fresh.row_seconds, new.row_seconds)
