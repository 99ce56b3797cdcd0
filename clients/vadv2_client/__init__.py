"""Python SDK for vadv2-serve (httpx + numpy only)."""

from .client import AsyncPlannerClient, Confidence, Plan, PlannerClient, RetryPolicy
from .errors import DeadlineExceededError, OverloadedError, PlannerError, ServerError, ValidationError

__all__ = [
    "PlannerClient",
    "AsyncPlannerClient",
    "Plan",
    "Confidence",
    "RetryPolicy",
    "PlannerError",
    "ValidationError",
    "OverloadedError",
    "DeadlineExceededError",
    "ServerError",
]
