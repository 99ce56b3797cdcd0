"""Python SDK for vadv2-serve (httpx + numpy only)."""

from .client import (
    AsyncPlannerClient,
    Confidence,
    DeadlineExceededError,
    OverloadedError,
    Plan,
    PlannerClient,
    PlannerError,
    RetryPolicy,
    ServerError,
    ValidationError,
)

__all__ = [
    "PlannerClient", "AsyncPlannerClient", "Plan", "Confidence", "RetryPolicy", "PlannerError", "ValidationError",
    "OverloadedError", "DeadlineExceededError", "ServerError",
]  # fmt: skip
