"""The SDK's errors, one per kind of answer, built from the server's error envelope."""

from __future__ import annotations

import datetime
import email.utils
import math

import httpx


class PlannerError(Exception):
    """Base class; `status`, `type`, `field` and `request_id` come from the server's envelope."""

    def __init__(
        self,
        message: str,
        status: int | None = None,
        type_: str | None = None,
        field: str | None = None,
        request_id: str | None = None,
    ):
        super().__init__(message)
        self.status, self.type, self.field, self.request_id = status, type_, field, request_id


class ValidationError(PlannerError):
    """422 / 400 / 413 / 415: the request is wrong; retrying will not help."""


class OverloadedError(PlannerError):
    """429 / 503 after every retry: the server is full or not ready."""

    def __init__(self, *args, retry_after: float | None = None, **kw):
        super().__init__(*args, **kw)
        self.retry_after = retry_after


class DeadlineExceededError(PlannerError):
    """504: the request's deadline passed before the server ran it."""


class ServerError(PlannerError):
    """5xx: a server fault; quote `request_id` when reporting it."""


def raise_for(response: httpx.Response) -> None:
    if response.status_code < 400:
        return
    try:
        body = response.json()
        err = body["error"]
        if isinstance(err, str):  # the /v2 routes' form: the message there, the rest beside it
            err = {**body, "message": err}
    except (ValueError, KeyError, TypeError):
        err = {"message": response.text[:500], "type": None}
    kw = dict(
        status=response.status_code,
        type_=err.get("type"),
        field=err.get("field"),
        request_id=err.get("request_id"),
    )
    msg = f"{response.status_code} {err.get('type')}: {err.get('message')}"
    if response.status_code in (429, 503):
        raise OverloadedError(msg, retry_after=_retry_after(response), **kw)
    if response.status_code == 504:
        raise DeadlineExceededError(msg, **kw)
    if response.status_code >= 500:
        raise ServerError(msg, **kw)
    raise ValidationError(msg, **kw)


def _retry_after(response: httpx.Response) -> float | None:
    """Retry-After as seconds (RFC 9110: delay-seconds or an HTTP date), never negative."""
    value = response.headers.get("retry-after")
    if value is None:
        return None
    try:
        seconds = float(value)
    except ValueError:
        try:
            when = email.utils.parsedate_to_datetime(value)
        except (TypeError, ValueError):
            return None
        if when.tzinfo is None:  # "-0000": UTC by RFC 5322
            when = when.replace(tzinfo=datetime.timezone.utc)
        seconds = (when - datetime.datetime.now(datetime.timezone.utc)).total_seconds()
    return max(seconds, 0.0) if math.isfinite(seconds) else None
