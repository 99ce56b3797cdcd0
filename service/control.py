"""The model repository extension of the Open Inference Protocol (Triton's): the repository's
index, and loading and unloading a model's versions, so tritonclient's `get_model_repository_index`,
`load_model` and `unload_model` work unchanged.

Load reads the model's folder again and serves the versions the policy picks there (a new
version 8 with `latest:1`: 8 is verified and warmed beside 7, traffic moves to it, 7 drains and is
unloaded). A version that fails its checks is not served; the answer names the reason and what
was served before keeps serving. Load and unload need model_control_mode=explicit; every route
here needs the bearer token when one is configured, else a loopback caller.
"""

from __future__ import annotations

import hmac
import json
import logging
from ipaddress import ip_address

from fastapi import APIRouter, Request
from pydantic import ValidationError

from vadv2.contract.features import InputError

from .decoding import read_body, validation_error
from .engine import ModelDirError
from .errors import ServiceError, documented
from .protocol import RepositoryIndexEntry, RepositoryRequest, V2Error
from .versions import Catalog, model_names, version_dirs

log = logging.getLogger("vadv2.service")
MAX_CONTROL_BODY = 64 << 10


def _is_loopback(host: str | None) -> bool:
    try:
        return host is not None and ip_address(host).is_loopback
    except ValueError:
        return False


def authorize(request: Request, settings) -> None:
    """401 without the configured bearer token; 403 for a non-loopback caller when none is set."""
    token = settings.control_token
    if token is not None:
        scheme, _, given = request.headers.get("authorization", "").partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(
            given.strip().encode(), token.get_secret_value().encode()
        ):
            raise ServiceError(
                401,
                "unauthorized",
                "the repository routes need Authorization: Bearer <control_token>",
                "Authorization",
            )
    elif not _is_loopback(request.client.host if request.client else None):
        raise ServiceError(
            403,
            "forbidden",
            "with no control_token configured the repository routes answer loopback callers only "
            "(set VADV2_CONTROL_TOKEN to allow others)",
        )


async def _parameters(request: Request, st) -> RepositoryRequest:
    """The optional JSON body of a load/unload call (tritonclient sends {} or its parameters)."""
    hold = st.bodies.hold()
    try:
        body = await read_body(request, MAX_CONTROL_BODY, hold)
    finally:
        hold.release()
    if not body.strip():
        return RepositoryRequest()
    try:
        req = RepositoryRequest.model_validate(json.loads(body))
    except ValueError as exc:
        if isinstance(exc, ValidationError):
            err = validation_error(exc)
            raise ServiceError(422, "validation_error", err.message, err.field) from None
        raise ServiceError(400, "bad_request", f"body is not valid JSON ({exc})") from None
    extra = sorted((req.parameters.model_extra or {}) if req.parameters else {})
    if extra:
        raise ServiceError(
            400,
            "bad_request",
            f"parameters {extra} are not supported: versions are loaded from the repository's folders as exported",
            f"parameters.{extra[0]}",
        )
    return req


def build_control_router(get_state) -> APIRouter:
    router = APIRouter(prefix="/v2/repository", tags=["model repository"], responses=documented(V2Error))

    def control(request: Request, explicit: bool):
        st = get_state(request)
        authorize(request, st.settings)
        if explicit and st.settings.model_control_mode != "explicit":
            raise ServiceError(
                409,
                "conflict",
                f"model control is {st.settings.model_control_mode!r}: load and unload need "
                "model_control_mode=explicit (and a model_repository)",
                "model_control_mode",
            )
        return st

    @router.post("/index", response_model=list[RepositoryIndexEntry])
    async def index(request: Request) -> list[RepositoryIndexEntry]:
        """Every version folder of the repository, READY where served, else UNAVAILABLE with why."""
        st = control(request, explicit=False)
        snap = st.catalog.current
        served = snap.served if snap is not None else {}
        root = st.settings.model_repository
        if root is None:
            return [RepositoryIndexEntry(name=n, version=v, state="READY") for n, v in served]
        entries = []
        for name in model_names(root):
            for version in version_dirs(root, name):
                key = (name, version)
                if key in served:
                    entries.append(RepositoryIndexEntry(name=name, version=version, state="READY"))
                    continue
                failure = st.catalog.failures.get(key)
                if failure is not None:
                    reason = failure
                elif name in st.catalog.unloaded:
                    reason = "unloaded"
                else:
                    reason = f"not in the version policy {st.settings.version_policy}"
                entries.append(
                    RepositoryIndexEntry(name=name, version=version, state="UNAVAILABLE", reason=reason)
                )
        return entries

    async def change(request: Request, name: str, catalog_call) -> dict:
        st = control(request, explicit=True)
        await _parameters(request, st)
        try:
            await catalog_call(st.catalog, name)
        except InputError as exc:
            raise ServiceError.from_input(exc) from None
        except ModelDirError as exc:  # a load's verification: nothing changed
            raise ServiceError(
                400, "load_failed", f"{name} not loaded, the served versions are unchanged: {exc}"
            ) from None
        return {}

    @router.post("/models/{name}/load")
    async def load(name: str, request: Request) -> dict:
        """Serve `name`'s versions as the policy picks them in its folder now."""
        return await change(request, name, Catalog.load)

    @router.post("/models/{name}/unload")
    async def unload(name: str, request: Request) -> dict:
        """Stop serving every version of `name`, once the requests they hold are answered."""
        return await change(request, name, Catalog.unload)

    return router
