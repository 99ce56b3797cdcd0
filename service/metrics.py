"""Prometheus metrics: low-cardinality names with units; one registry per app so tests and
multiple apps in one process do not collide."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info

LATENCY_BUCKETS = (
    0.001,
    0.0025,
    0.005,
    0.01,
    0.025,
    0.05,
    0.075,
    0.1,
    0.15,
    0.2,
    0.3,
    0.5,
    0.75,
    1.0,
    2.0,
    5.0,
    10.0,
)


class Metrics:
    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        self.request_duration = Histogram(
            "vadv2_request_duration_seconds",
            "HTTP request duration by route and status class",
            ["route", "status_class"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.queue_wait = Histogram(
            "vadv2_queue_wait_seconds",
            "time from arrival to the start of the request's batch",
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.inference = Histogram(
            "vadv2_inference_duration_seconds",
            "graph run time per micro-batch",
            ["stage"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.batch_size = Histogram(
            "vadv2_batch_size",
            "requests per micro-batch",
            buckets=(1, 2, 3, 4, 6, 8, 12, 16, 32, 64),
            registry=r,
        )
        self.queue_depth = Gauge("vadv2_queue_depth", "requests queued or running", registry=r)
        self.rejections = Counter(
            "vadv2_rejections_total", "requests refused or dropped", ["reason"], registry=r
        )
        self.decisions = Counter("vadv2_decisions_total", "plans by decision", ["decision"], registry=r)
        # Kept apart from request_duration: a client that left is neither a success nor our error.
        self.client_disconnects = Counter(
            "vadv2_client_disconnects_total",
            "requests whose client went away before the answer",
            ["route"],
            registry=r,
        )
        self.model_info = Info("vadv2_model", "the served model", registry=r)
