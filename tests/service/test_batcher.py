"""`collect`, the batcher's one decision, with a real queue and deque, real PlanJobs and asyncio
futures, and an injected clock: which jobs run together, which wait, which expire, which are
dropped, and how long it waits."""

from __future__ import annotations

import asyncio
import math
import queue
import threading
import time
from collections import deque

import numpy as np
import pytest

from vadv2.service.batcher import Pending, collect
from vadv2.service.pipeline import PlanJob

T = 6  # waypoints


class Clock:
    """A fake time.monotonic: stands still unless told to move (or moves `step` per reading)."""

    def __init__(self, t: float = 100.0, step: float = 0.0):
        self.t, self.step = t, step

    def __call__(self) -> float:
        now = self.t
        self.t += self.step
        return now


@pytest.fixture
def loop():
    loop = asyncio.new_event_loop()
    yield loop
    loop.close()


@pytest.fixture
def make(loop):
    """make(name, k=0, deadline=inf) -> a Pending holding a real PlanJob with k candidates."""

    def make(name: str, k: int = 0, deadline: float = math.inf) -> Pending:
        job = PlanJob(
            request_id=name,
            navi=np.eye(6, dtype=np.float32)[0],
            ego_state=np.zeros(5, np.float32),
            candidates=np.zeros((k, T, 2), np.float32),
            scene=None,
            images=None,
            top_k=1,
            threshold=0.15,
            return_distribution=False,
            rule_filter=False,
            arrival=0.0,
            deadline=deadline,
        )
        return Pending(job, loop.create_future(), loop)

    return make


def ids(pendings) -> list[str]:
    return [p.job.request_id for p in pendings]


def queued(*pendings) -> queue.Queue:
    q: queue.Queue = queue.Queue()
    for p in pendings:
        q.put(p)
    return q


def test_batch_fills_up_to_max_size_in_arrival_order(make):
    q = queued(*(make(f"j{i}") for i in range(5)))
    carry: deque = deque()
    batch, expired = collect(q, carry, max_size=3, max_delay_s=0.0, now=Clock())
    assert ids(batch) == ["j0", "j1", "j2"] and expired == []
    assert q.qsize() == 2 and not carry  # the rest stay queued for the next call
    batch, _ = collect(q, carry, max_size=3, max_delay_s=0.0, now=Clock())
    assert ids(batch) == ["j3", "j4"]


def test_jobs_with_another_candidate_count_wait_in_carry_in_order(make):
    q = queued(make("a0", k=0), make("b2", k=2), make("a1", k=0), make("c2", k=2), make("d1", k=1))
    carry: deque = deque()
    batch, _ = collect(q, carry, max_size=8, max_delay_s=0.0, now=Clock())
    # One batch has one K, so its outputs have one shape.
    assert ids(batch) == ["a0", "a1"]
    assert ids(carry) == ["b2", "c2", "d1"] and q.empty()
    # The next batch starts from the carry, oldest first, and again holds back other Ks.
    batch, _ = collect(q, carry, max_size=8, max_delay_s=0.0, now=Clock())
    assert ids(batch) == ["b2", "c2"] and ids(carry) == ["d1"]
    batch, _ = collect(q, carry, max_size=8, max_delay_s=0.0, now=Clock())
    assert ids(batch) == ["d1"] and not carry


def test_carry_comes_before_the_queue_and_held_jobs_keep_their_place(make):
    carry = deque([make("c0", k=1), make("c1", k=3), make("c2", k=1)])
    q = queued(make("q0", k=1), make("q1", k=3))
    batch, _ = collect(q, carry, max_size=8, max_delay_s=0.0, now=Clock())
    assert ids(batch) == ["c0", "c2", "q0"]
    assert ids(carry) == ["c1", "q1"]  # held from the carry first, then from the queue


def test_a_full_batch_from_the_carry_leaves_the_queue_alone(make):
    carry = deque([make("c0"), make("c1"), make("c2")])
    q = queued(make("q0"))
    batch, _ = collect(q, carry, max_size=2, max_delay_s=0.0, now=Clock())
    assert ids(batch) == ["c0", "c1"] and ids(carry) == ["c2"] and q.qsize() == 1


def test_expired_jobs_are_returned_apart_and_not_batched(make):
    clock = Clock(t=10.0)
    q = queued(make("late", deadline=9.0), make("ok", deadline=11.0), make("edge", deadline=10.0))
    carry = deque([make("stale", deadline=1.0)])
    batch, expired = collect(q, carry, max_size=8, max_delay_s=0.0, now=clock)
    assert ids(batch) == ["ok"]
    assert ids(expired) == ["stale", "late", "edge"]  # a deadline equal to now has passed
    assert not carry and q.empty()
    assert not any(p.future.done() for p in expired)  # answering them (504) is the caller's job


def test_jobs_that_cannot_be_computed_in_their_batch_expire_now(make):
    """Rows taking 0.5 s: in a batch of three (1.5 s) the jobs 0.3 and 1.2 s from their deadlines
    are answered 504 at once, not after the work (with batching on, such jobs were run and then
    504'd up to 1 s late). The latest deadline always runs, even when the estimate says it is
    late, and so does a batch of one: an estimate too long must not expire every job."""
    q = queued(make("short", deadline=10.3), make("ok", deadline=11.6), make("mid", deadline=11.2))
    batch, expired = collect(q, deque(), max_size=8, max_delay_s=0.0, now=Clock(t=10.0), run_s=0.5)
    assert ids(batch) == ["ok"] and ids(expired) == ["short", "mid"]
    q = queued(make("a", deadline=10.1), make("b", deadline=10.2))
    batch, expired = collect(q, deque(), max_size=8, max_delay_s=0.0, now=Clock(t=10.0), run_s=0.5)
    assert ids(batch) == ["b"] and ids(expired) == ["a"]
    batch, expired = collect(
        queued(make("alone", deadline=10.1)), deque(), 8, 0.0, now=Clock(t=10.0), run_s=0.5
    )
    assert ids(batch) == ["alone"] and expired == []


def test_only_expired_jobs_give_an_empty_batch_with_the_expired(make):
    q = queued(make("late", deadline=5.0))
    batch, expired = collect(q, deque(), max_size=4, max_delay_s=0.0, now=Clock(t=10.0), block_s=0.01)
    assert batch == [] and ids(expired) == ["late"]


def test_cancelled_futures_are_dropped_and_reported(make):
    gone_q, gone_carry = make("gone_q"), make("gone_carry")
    gone_q.future.cancel()  # the handler was cancelled: its client disconnected
    gone_carry.future.cancel()
    q = queued(make("a"), gone_q, make("b"))
    carry = deque([gone_carry])
    dropped: list[Pending] = []
    batch, expired = collect(q, carry, max_size=8, max_delay_s=0.0, now=Clock(), on_dropped=dropped.append)
    assert ids(batch) == ["a", "b"] and expired == []
    assert ids(dropped) == ["gone_carry", "gone_q"]
    assert not carry and q.empty()  # dropped jobs are in neither list, nor held anywhere


def test_a_dropped_job_is_dropped_even_when_expired_and_without_a_callback(make):
    both = make("both", deadline=0.0)
    both.future.cancel()
    batch, expired = collect(queued(both), deque(), 4, 0.0, now=Clock(t=10.0), block_s=0.01)
    assert batch == [] and expired == []  # no 504 for a client that is gone


def test_empty_queue_returns_nothing_after_block_s(make):
    start = time.monotonic()
    batch, expired = collect(queue.Queue(), deque(), max_size=4, max_delay_s=5.0, now=Clock(), block_s=0.05)
    elapsed = time.monotonic() - start
    assert (batch, expired) == ([], [])
    # It blocked for block_s (so the worker loop does not spin), not for max_delay_s.
    assert 0.04 <= elapsed < 2.5


def test_no_delay_takes_what_is_queued_without_waiting(make):
    q = queued(make("a"), make("b"), make("c"))
    start = time.monotonic()
    batch, _ = collect(q, deque(), max_size=8, max_delay_s=0.0, block_s=5.0)
    assert ids(batch) == ["a", "b", "c"]
    assert time.monotonic() - start < 2.5  # did not wait for a batch of 8


def test_delay_window_waits_for_a_job_arriving_later(make):
    q = queued(make("first"))
    late = make("late")
    timer = threading.Timer(0.05, q.put, args=(late,))
    timer.start()
    try:
        start = time.monotonic()
        batch, _ = collect(q, deque(), max_size=2, max_delay_s=5.0)
        elapsed = time.monotonic() - start
    finally:
        timer.cancel()
    assert ids(batch) == ["first", "late"]
    assert elapsed < 2.5  # a full batch returns at once, without waiting out the window


def test_delay_window_closes_with_a_partial_batch(make):
    q = queued(make("first"))
    start = time.monotonic()
    batch, _ = collect(q, deque(), max_size=8, max_delay_s=0.1)
    elapsed = time.monotonic() - start
    assert ids(batch) == ["first"]
    assert 0.08 <= elapsed < 2.5  # the window, not block_s or a hang


def test_delay_window_is_measured_on_the_injected_clock(make):
    # Each reading of this clock moves 10 s, so the 5 s window is over at once: collect does not
    # sleep, yet still takes every job already queued (the window bounds waiting, not draining).
    q = queued(make("a"), make("b"), make("c"))
    start = time.monotonic()
    batch, _ = collect(q, deque(), max_size=8, max_delay_s=5.0, now=Clock(step=10.0))
    assert ids(batch) == ["a", "b", "c"]
    assert time.monotonic() - start < 2.5
