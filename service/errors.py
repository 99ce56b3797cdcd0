"""The one error envelope: every 4xx/5xx the service sends is an ErrorEnvelope built here."""

from __future__ import annotations

from fastapi.responses import JSONResponse

from vadv2.contract.features import InputError

from .protocol import ErrorBody, ErrorEnvelope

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


def error_response(
    status: int, type_: str, message: str, field=None, request_id=None, retry_after=None
) -> JSONResponse:
    message = bounded(message)
    if field is not None:
        field = bounded(field, 200)
    body = ErrorEnvelope(
        error=ErrorBody(code=status, type=type_, message=message, field=field, request_id=request_id)
    )
    headers = {"Retry-After": str(max(1, round(retry_after)))} if retry_after is not None else None
    return JSONResponse(body.model_dump(), status_code=status, headers=headers)
