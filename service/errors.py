"""The one error envelope: every 4xx/5xx the service sends is an ErrorEnvelope built here."""

from __future__ import annotations

from fastapi.responses import JSONResponse

from vadv2.contract.features import InputError

from .protocol import ErrorBody, ErrorEnvelope, V2Error

MAX_MESSAGE_CHARS = 500  # messages quote client input (a navi string, a dtype); bound what we echo


class ServiceError(Exception):
    def __init__(
        self,
        status: int,
        type_: str,
        message: str,
        field: str | None = None,
        retry_after: float | None = None,
    ):
        super().__init__(message)
        self.status, self.type, self.message, self.field, self.retry_after = (
            status,
            type_,
            message,
            field,
            retry_after,
        )

    @classmethod
    def from_input(cls, exc: InputError) -> ServiceError:
        return cls(exc.status, exc.type, exc.message, exc.field)


def bounded(text: str, limit: int = MAX_MESSAGE_CHARS) -> str:
    """`text` cut to `limit` characters (it may quote client input), marked where cut."""
    return text if len(text) <= limit else text[:limit] + "..."


ERROR_STATUSES = {
    400: "malformed body",
    401: "missing or wrong bearer token (repository routes)",
    403: "not a loopback caller (repository routes without a token)",
    404: "unknown model or version",
    405: "method not allowed",
    409: "model control is off (repository load and unload)",
    413: "body too large",
    415: "unsupported content type",
    422: "invalid field",
    429: "queue full (Retry-After)",
    500: "internal error",
    503: "not ready (Retry-After)",
    504: "deadline exceeded before the request ran",
}


def documented(model) -> dict:
    """The error statuses for an OpenAPI `responses=`, each answered with `model`."""
    return {code: {"model": model, "description": text} for code, text in ERROR_STATUSES.items()}


def is_v2(path: str) -> bool:
    return path == "/v2" or path.startswith("/v2/")


def error_response(
    status: int, type_: str, message: str, field=None, request_id=None, retry_after=None, v2: bool = False
) -> JSONResponse:
    """The envelope (`v2`: in the protocol's form, for the /v2 routes)."""
    message = bounded(message)
    if field is not None:
        field = bounded(field, 200)
    error = ErrorBody(code=status, type=type_, message=message, field=field, request_id=request_id)
    body = (
        V2Error(error=message, **error.model_dump(exclude={"message"})) if v2 else ErrorEnvelope(error=error)
    )
    headers = {"Retry-After": str(max(1, round(retry_after)))} if retry_after is not None else {}
    if status == 401:
        headers["WWW-Authenticate"] = "Bearer"
    return JSONResponse(body.model_dump(), status_code=status, headers=headers or None)
