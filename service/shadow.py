"""Shadow mode: a candidate version plans every request the primary answered, off the response
path, and its plans are compared with the primary's on the same inputs: top-1 agreement, top-5
overlap, |delta top-1 p|, learned/fallback decision flips, the top-1 plans' distance, and the
shadow's latency.

The shadow's job is offered after the primary's answer is built, to the shadow's own batcher,
and nobody awaits it. It is dropped (and counted) instead of queued when the primary has work
waiting or the shadow already has max_shadow_queue jobs: under load the shadow yields first.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections import deque

import numpy as np

from .lineup import same_inputs
from .metrics import Metrics
from .pipeline import PlanJob
from .protocol import PlanResponse, ShadowSummary
from .response import encode

log = logging.getLogger("vadv2.service")

TOP_K = 5
# Two waypoints closer than this are the same trajectory (vocabularies of different exports).
SAME_TRAJECTORY_M = 1e-3
LATENCY_WINDOW = 1024


def _points(response: PlanResponse) -> np.ndarray:
    """(K, T, 2) waypoints of the ranked trajectories."""
    return np.array([[(w.x, w.y) for w in t.waypoints] for t in response.trajectories], np.float64)


def compare(primary: PlanResponse, shadow: PlanResponse) -> dict[str, float]:
    """One request's figures: agreement of the top-1 plans, the share of the shadow's top 5 in the
    primary's top 5, |delta top-1 p|, whether the decision flipped, the top-1 plans' mean distance."""
    a, b = _points(primary), _points(shadow)
    same = np.abs(a[:, None] - b[None, :]).max(axis=(2, 3)) <= SAME_TRAJECTORY_M  # (Ka, Kb)
    return {
        "top1_agree": float(same[0, 0]),
        "top5_overlap": float(same.any(axis=0).sum()) / max(len(b), 1),
        "top1_p_delta": abs(primary.confidence.top1 - shadow.confidence.top1),
        "decision_flip": float(primary.decision.use != shadow.decision.use),
        "top1_distance_m": float(np.linalg.norm(a[0] - b[0], axis=-1).mean()),
    }


class Shadow:
    """The running comparison of one (primary, shadow) pair of versions."""

    def __init__(self, metrics: Metrics, max_queue: int):
        self.metrics, self.max_queue = metrics, max_queue
        self.pending = 0
        self.reset(None, None)

    def reset(self, primary: str | None, shadow: str | None) -> None:
        self.primary, self.shadow = primary, shadow
        self.compared = 0
        self.sums = dict.fromkeys(
            ("top1_agree", "top5_overlap", "top1_p_delta", "decision_flip", "top1_distance_m"), 0.0
        )
        self.dropped: dict[str, int] = {}
        self.failed = 0
        self.latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)

    def drop(self, reason: str) -> None:
        self.dropped[reason] = self.dropped.get(reason, 0) + 1
        self.metrics.shadow_requests.labels(self.shadow or "", reason).inc()
        return None

    def offer(self, snap, primary, job: PlanJob, row: dict, started: float):
        """Plans `job` on the snapshot's shadow version after the primary (`primary`, its `row`)
        has answered it. Returns the shadow's future, or None where the job was not run."""
        shadow = snap.shadow
        if shadow is None or shadow is primary or primary.role == "shadow":
            return None
        if (self.primary, self.shadow) != (primary.info.version, shadow.info.version):
            self.reset(primary.info.version, shadow.info.version)
        if not same_inputs(primary.info, shadow.info):
            return self.drop("incompatible")
        if self.pending >= self.max_queue or primary.batcher.queued():
            return self.drop("load")
        probe = dataclasses.replace(job, top_k=TOP_K, return_distribution=False, timings={})
        probe.deadline = time.monotonic() + 10.0
        try:
            future = shadow.batcher.submit(probe)
        except Exception:  # a full queue (Overloaded), or a batcher stopping
            return self.drop("load")
        reference = encode(probe, row, primary.info, started)
        self.pending += 1
        queued = time.monotonic()

        def done(f) -> None:
            self.pending -= 1
            if (self.primary, self.shadow) != (primary.info.version, shadow.info.version):
                return  # the pair changed meanwhile
            if f.cancelled() or f.exception() is not None:
                self.failed += 1
                self.metrics.shadow_requests.labels(self.shadow, "failed").inc()
                return
            shadow_row, shadow_started = f.result()
            try:
                figures = compare(reference, encode(probe, shadow_row, shadow.info, shadow_started))
            except Exception:  # non-finite scores, say: the candidate's problem, not the answer's
                log.exception("shadow comparison failed")
                self.failed += 1
                self.metrics.shadow_requests.labels(self.shadow, "failed").inc()
                return
            self.record(figures, time.monotonic() - queued)

        future.add_done_callback(done)
        return future

    def record(self, figures: dict[str, float], latency_s: float) -> None:
        self.compared += 1
        for k, v in figures.items():
            self.sums[k] += v
        self.latencies.append(latency_s)
        m, labels = self.metrics, (self.primary, self.shadow)
        m.shadow_requests.labels(self.shadow, "compared").inc()
        m.shadow_top1_agree.labels(*labels).inc(figures["top1_agree"])
        m.shadow_decision_flips.labels(*labels).inc(figures["decision_flip"])
        m.shadow_top5_overlap.labels(*labels).observe(figures["top5_overlap"])
        m.shadow_top1_p_delta.labels(*labels).observe(figures["top1_p_delta"])
        m.shadow_latency.labels(self.shadow).observe(latency_s)

    def summary(self, name: str) -> ShadowSummary:
        n = max(self.compared, 1)
        ranked = sorted(self.latencies)

        def pct(q: float) -> float | None:
            return ranked[min(int(q * len(ranked)), len(ranked) - 1)] * 1000.0 if ranked else None

        return ShadowSummary(
            model_name=name,
            primary_version=self.primary,
            shadow_version=self.shadow,
            compared=self.compared,
            dropped=dict(self.dropped),
            failed=self.failed,
            top1_agreement=self.sums["top1_agree"] / n if self.compared else None,
            top5_overlap=self.sums["top5_overlap"] / n if self.compared else None,
            mean_abs_top1_p_delta=self.sums["top1_p_delta"] / n if self.compared else None,
            decision_flip_rate=self.sums["decision_flip"] / n if self.compared else None,
            mean_top1_distance_m=self.sums["top1_distance_m"] / n if self.compared else None,
            latency_p50_ms=pct(0.5),
            latency_p99_ms=pct(0.99),
        )
