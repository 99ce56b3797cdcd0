"""Prometheus metrics: low-cardinality names with units; one registry per app so tests and
multiple apps in one process do not collide."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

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
            "request duration by route, status class and the model version that answered ('' before one was chosen)",
            ["route", "status_class", "model_version"],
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
            ["stage", "model_version"],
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
        self.decisions = Counter(
            "vadv2_decisions_total", "plans by decision", ["decision", "model_version"], registry=r
        )
        # Kept apart from request_duration: a client that left is neither a success nor our error.
        self.client_disconnects = Counter(
            "vadv2_client_disconnects_total",
            "requests whose client went away before the answer",
            ["route"],
            registry=r,
        )
        self.model_loaded = Gauge(
            "vadv2_model_loaded",
            "1 per served version (role serving or shadow)",
            ["name", "version", "checksum", "planner_variant", "execution_provider", "role"],
            registry=r,
        )
        self.shadow_requests = Counter(
            "vadv2_shadow_requests_total",
            "shadow requests by outcome: compared, load or incompatible (dropped), failed",
            ["shadow_version", "outcome"],
            registry=r,
        )
        pair = ["primary_version", "shadow_version"]
        self.shadow_top1_agree = Counter(
            "vadv2_shadow_top1_agree_total", "compared requests whose top-1 plans agree", pair, registry=r
        )
        self.shadow_decision_flips = Counter(
            "vadv2_shadow_decision_flips_total",
            "compared requests whose learned/fallback decision differs",
            pair,
            registry=r,
        )
        self.shadow_top5_overlap = Histogram(
            "vadv2_shadow_top5_overlap",
            "share of the shadow's top 5 in the primary's top 5",
            pair,
            buckets=(0.0, 0.2, 0.4, 0.6, 0.8, 1.0),
            registry=r,
        )
        self.shadow_top1_p_delta = Histogram(
            "vadv2_shadow_top1_p_delta",
            "|top-1 probability, primary - shadow|",
            pair,
            buckets=(0.001, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0),
            registry=r,
        )
        self.shadow_latency = Histogram(
            "vadv2_shadow_latency_seconds",
            "shadow queue + run time",
            ["shadow_version"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
