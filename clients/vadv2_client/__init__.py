"""Python SDK for vadv2-serve (httpx + numpy; GrpcPlannerClient needs the `grpc` extra)."""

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
    "GrpcPlannerClient",
]


def __getattr__(name: str):
    # Imported on first use: gRPC needs the `grpc` extra, which the HTTP clients do not.
    if name == "GrpcPlannerClient":
        from .grpc_client import GrpcPlannerClient

        return GrpcPlannerClient
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
