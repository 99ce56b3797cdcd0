"""PlannerClient and AsyncPlannerClient: typed calls to vadv2-serve.

Binary transport (safetensors body) by default, JSON selectable. Connection pooling through one
httpx client, timeouts, and retries with exponential backoff and full jitter on 429 / 503 (and
connection errors), honouring Retry-After; 4xx other than 429, and a read timeout (the server has the
request), are never retried.
"""

from __future__ import annotations

import asyncio
import base64
import json
import random
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from .codec import to_base64, write_safetensors
from .errors import OverloadedError, ServerError, raise_for

SAFETENSORS = "application/x-safetensors"


@dataclass(frozen=True)
class Confidence:
    top1: float
    margin: float
    normalized_entropy: float
    # Mass of the likely plans that conflict with the model's own predicted scene (image requests).
    conflict: float | None = None


@dataclass(frozen=True)
class Plan:
    """A ranked plan. trajectories (K, T, 2) metres in the ego frame (x forward, y left);
    times (T,) seconds; probabilities (K,)."""

    request_id: str
    trajectories: np.ndarray
    times: np.ndarray
    probabilities: np.ndarray
    sources: list[str]
    indices: np.ndarray
    confidence: Confidence
    decision: str
    threshold: float
    reason: str
    model: dict
    timings: dict
    distribution: np.ndarray | None = None
    rule_filter: dict | None = None  # {"dropped", "kept", "all_conflicting"} when asked for
    conflict_threshold: float | None = None  # image requests: the conflict mass above which it falls back
    refined: np.ndarray | None = None  # (T, 2): the top-1 after the server's post-solver, where it ran
    raw: dict = field(default_factory=dict, repr=False)

    @property
    def use_learned(self) -> bool:
        return self.decision == "learned"

    def learned_trajectory(self) -> np.ndarray | None:
        """The trajectory (T, 2) to drive: the refined top-1 where the post-solver ran, else
        the top-1; None when the server says fall back to the rule-based planner."""
        if not self.use_learned:
            return None
        return self.trajectories[0] if self.refined is None else self.refined

    @classmethod
    def from_http(cls, response: httpx.Response) -> Plan:
        """A 200 answer -> Plan; an answer that is not a whole, finite plan is a ServerError (a
        proxy's page, a truncated body, another server on the port), not a KeyError."""
        try:
            plan = cls.from_response(response.json())
        except (ValueError, KeyError, TypeError, IndexError) as exc:
            raise ServerError(
                f"{response.status_code} answer is not a plan ({type(exc).__name__}: {str(exc)[:200]}): "
                f"{response.text[:200]!r}",
                status=response.status_code,
            ) from None
        arrays = (plan.trajectories, plan.probabilities, *(() if plan.refined is None else (plan.refined,)))
        if not all(np.isfinite(a).all() for a in arrays):
            raise ServerError(
                "the plan holds NaN or Inf", status=response.status_code, request_id=plan.request_id
            )
        return plan

    @classmethod
    def from_response(cls, body: dict) -> Plan:
        ranked = body["trajectories"]
        return cls(
            request_id=body["request_id"],
            trajectories=np.array([[[w["x"], w["y"]] for w in t["waypoints"]] for t in ranked], np.float32),
            times=np.array([w["t"] for w in ranked[0]["waypoints"]], np.float32),
            probabilities=np.array([t["probability"] for t in ranked], np.float32),
            sources=[t["source"] for t in ranked],
            indices=np.array([t["index"] for t in ranked]),
            # Read by field name, so a server that adds a signal does not break this SDK.
            confidence=Confidence(**{f.name: body["confidence"].get(f.name) for f in fields(Confidence)}),
            decision=body["decision"]["use"],
            threshold=body["decision"]["threshold"],
            reason=body["decision"]["reason"],
            model=body["model"],
            timings=body["timings"],
            distribution=None
            if body.get("distribution") is None
            else np.asarray(body["distribution"], np.float32),
            rule_filter=body.get("rule_filter"),
            conflict_threshold=body["decision"].get("conflict_threshold"),
            refined=None
            if body.get("refined") is None
            else np.array([[w["x"], w["y"]] for w in body["refined"]], np.float32),
            raw=body,
        )


def _image_payload(images: Any) -> Any:
    """Paths or bytes of PNG/JPEG frames -> base64 strings; a (history, H, W) uint8 array as is."""
    if isinstance(images, np.ndarray):
        return images
    frames = []
    for item in images:
        raw = Path(item).read_bytes() if isinstance(item, (str, Path)) else bytes(item)
        frames.append(base64.b64encode(raw).decode())
    return frames


@dataclass
class _Call:
    content: bytes
    headers: dict[str, str]


def build_plan_body(
    *,
    scene: Mapping[str, np.ndarray | tuple[np.ndarray, np.ndarray]] | None = None,
    images: Any = None,
    navi: str | int = "follow_lane",
    ego_state: Mapping[str, float] | Sequence[float],
    candidates: np.ndarray | None = None,
    top_k: int = 5,
    return_distribution: bool = False,
    confidence_threshold: float | None = None,
    deadline_ms: float | None = None,
    request_id: str | None = None,
    rule_filter: bool = False,
    conflict_threshold: float | None = None,
    previous_plan: np.ndarray | None = None,
    consistency_weight: float | None = None,
    refine_tolerance: float | None = None,
    model_version: str | None = None,
    binary: bool = True,
) -> _Call:
    """The /plan body for an encoded scene (group -> tokens (M, D) or (tokens, mask)) or images.
    previous_plan: (M, 3) rows of (t s from now, x, y) in the current ego frame, the plan being
    driven; with consistency_weight (per metre) the server prefers trajectories close to it.
    refine_tolerance (m): the answer's `refined` is the top-1 after the server's post-solver,
    smoothed from ego_state's speed and acceleration; None: the model's own tolerance; 0: none.
    model_version: a served version (GET /model lists them); None: the newest serving one."""
    options = {
        "top_k": top_k,
        "return_distribution": return_distribution,
        "confidence_threshold": confidence_threshold,
        "deadline_ms": deadline_ms,
        "request_id": request_id,
        "rule_filter": rule_filter or None,
        "conflict_threshold": conflict_threshold,
        "consistency_weight": consistency_weight,
        "refine_tolerance": refine_tolerance,
        "model_version": model_version,
    }
    options = {k: v for k, v in options.items() if v is not None}
    arrays: dict[str, np.ndarray] = {}
    for name, value in (scene or {}).items():
        tokens, mask = value if isinstance(value, tuple) else (value, None)
        arrays[f"{name}_tokens"] = np.asarray(tokens, np.float32)
        if mask is not None:
            arrays[f"{name}_mask"] = np.asarray(mask, bool)
    for name, value in (("candidates", candidates), ("previous_plan", previous_plan)):
        if value is not None:
            arrays[name] = np.asarray(value, np.float32)
    image_payload = None if images is None else _image_payload(images)
    if binary and (image_payload is None or isinstance(image_payload, np.ndarray)):
        if isinstance(image_payload, np.ndarray):
            arrays["images"] = np.asarray(image_payload, np.uint8)
        # Every value JSON-encoded, strings included, so a request id "123" stays a string.
        meta = {k: json.dumps(v) for k, v in options.items()}
        meta["navi"] = json.dumps(navi)
        meta["ego_state"] = json.dumps(
            dict(ego_state) if isinstance(ego_state, Mapping) else [float(v) for v in ego_state]
        )
        return _Call(write_safetensors(arrays, meta), {"content-type": SAFETENSORS})
    body: dict[str, Any] = {
        **options,
        "navi": navi,
        "ego_state": dict(ego_state) if isinstance(ego_state, Mapping) else [float(v) for v in ego_state],
    }
    groups = {k[: -len("_tokens")] for k in arrays if k.endswith("_tokens")}
    if groups:
        body["scene"] = {
            g: {
                "tokens": to_base64(arrays[f"{g}_tokens"]),
                **({"mask": to_base64(arrays[f"{g}_mask"])} if f"{g}_mask" in arrays else {}),
            }
            for g in groups
        }
    for name in ("candidates", "previous_plan"):
        if name in arrays:
            body[name] = to_base64(arrays[name])
    if image_payload is not None:
        body["images"] = to_base64(image_payload) if isinstance(image_payload, np.ndarray) else image_payload
    return _Call(json.dumps(body).encode(), {"content-type": "application/json"})


def _model_params(vocabulary: bool, version: str | None) -> dict[str, str]:
    return {"vocabulary": str(vocabulary).lower(), **({"version": version} if version else {})}


@dataclass
class RetryPolicy:
    attempts: int = 4  # total tries, the first included
    base_delay_s: float = 0.05
    max_delay_s: float = 2.0

    def delay(self, attempt: int, retry_after: float | None) -> float:
        backoff = random.uniform(0, min(self.max_delay_s, self.base_delay_s * 2**attempt))  # full jitter
        return max(backoff, min(retry_after or 0.0, self.max_delay_s))


class _Base:
    def __init__(self, url: str, timeout: float, retry: RetryPolicy | None, binary: bool):
        self.url = url.rstrip("/")
        self.timeout = timeout
        self.retry = retry or RetryPolicy()
        self.binary = binary

    def _backoff(self, attempt: int, exc: Exception) -> float:
        """Seconds to wait before the next try; raises when this was the last one."""
        if isinstance(exc, httpx.ReadTimeout):
            # The server has the request and is slow: another try would only add to its load and
            # multiply the caller's wait.
            raise ServerError(f"no answer from {self.url} within the {self.timeout:g} s timeout") from exc
        if attempt == self.retry.attempts - 1:
            if isinstance(exc, httpx.TransportError):
                raise ServerError(f"cannot reach {self.url}: {exc}") from exc
            raise exc
        return self.retry.delay(attempt, getattr(exc, "retry_after", None))

    def _body(self, kwargs: dict) -> _Call:
        kwargs.setdefault("binary", self.binary)
        return build_plan_body(**kwargs)


class PlanCalls:
    """plan() and plan_images() of the synchronous clients, over their transport's `_plan`."""

    def _plan(self, fields: dict) -> Plan:
        raise NotImplementedError

    def plan(
        self,
        scene: Mapping[str, Any],
        ego_state: Mapping[str, float] | Sequence[float],
        navi: str | int = "follow_lane",
        **options,
    ) -> Plan:
        """Plan from an encoded scene: {group: tokens (M, D) float32 or (tokens, mask (M,) bool)}."""
        return self._plan(dict(scene=scene, ego_state=ego_state, navi=navi, **options))

    def plan_images(
        self,
        images: Any,
        ego_state: Mapping[str, float] | Sequence[float],
        navi: str | int = "follow_lane",
        **options,
    ) -> Plan:
        """Plan from sensor frames: a (history, H, W) uint8 array, or PNG/JPEG paths or bytes, oldest first."""
        return self._plan(dict(images=images, ego_state=ego_state, navi=navi, **options))


class PlannerClient(PlanCalls, _Base):
    """Synchronous client. Use as a context manager, or call close()."""

    def __init__(
        self,
        url: str = "http://127.0.0.1:8000",
        timeout: float = 10.0,
        retry: RetryPolicy | None = None,
        binary: bool = True,
        max_connections: int = 16,
    ):
        super().__init__(url, timeout, retry, binary)
        self._http = httpx.Client(timeout=timeout, limits=httpx.Limits(max_connections=max_connections))

    def __enter__(self) -> PlannerClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _send(
        self, method: str, path: str, call: _Call | None = None, params: dict | None = None
    ) -> httpx.Response:
        for attempt in range(self.retry.attempts):
            try:
                r = self._http.request(
                    method,
                    self.url + path,
                    content=call.content if call else None,
                    headers=call.headers if call else None,
                    params=params,
                )
                raise_for(r)
                return r
            except (OverloadedError, httpx.TransportError) as exc:
                time.sleep(self._backoff(attempt, exc))
        raise AssertionError("unreachable")

    def _plan(self, fields: dict) -> Plan:
        return Plan.from_http(self._send("POST", "/plan", self._body(fields)))

    def health(self) -> bool:
        return self._http.get(self.url + "/healthz").status_code == 200

    def ready(self) -> bool:
        try:
            return self._http.get(self.url + "/readyz").status_code == 200
        except httpx.TransportError:
            return False

    def model_info(self, vocabulary: bool = False, version: str | None = None) -> dict:
        """GET /model: the served versions, and one version's inputs (default: /plan's)."""
        return self._send("GET", "/model", params=_model_params(vocabulary, version)).json()

    def shadow_summary(self, model: str = "vadv2") -> dict:
        """The shadow version against the primary on the traffic since the pair was set."""
        return self._send("GET", f"/v2/models/{model}/shadow").json()


class AsyncPlannerClient(_Base):
    """asyncio client with the same methods as PlannerClient."""

    def __init__(
        self,
        url: str = "http://127.0.0.1:8000",
        timeout: float = 10.0,
        retry: RetryPolicy | None = None,
        binary: bool = True,
        max_connections: int = 64,
    ):
        super().__init__(url, timeout, retry, binary)
        self._http = httpx.AsyncClient(timeout=timeout, limits=httpx.Limits(max_connections=max_connections))

    async def __aenter__(self) -> AsyncPlannerClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def close(self) -> None:
        await self._http.aclose()

    async def _send(
        self, method: str, path: str, call: _Call | None = None, params: dict | None = None
    ) -> httpx.Response:
        for attempt in range(self.retry.attempts):
            try:
                r = await self._http.request(
                    method,
                    self.url + path,
                    content=call.content if call else None,
                    headers=call.headers if call else None,
                    params=params,
                )
                raise_for(r)
                return r
            except (OverloadedError, httpx.TransportError) as exc:
                await asyncio.sleep(self._backoff(attempt, exc))
        raise AssertionError("unreachable")

    async def plan(
        self, scene: Mapping[str, Any], ego_state, navi: str | int = "follow_lane", **options
    ) -> Plan:
        r = await self._send(
            "POST", "/plan", self._body(dict(scene=scene, ego_state=ego_state, navi=navi, **options))
        )
        return Plan.from_http(r)

    async def plan_images(self, images: Any, ego_state, navi: str | int = "follow_lane", **options) -> Plan:
        r = await self._send(
            "POST", "/plan", self._body(dict(images=images, ego_state=ego_state, navi=navi, **options))
        )
        return Plan.from_http(r)

    async def health(self) -> bool:
        return (await self._http.get(self.url + "/healthz")).status_code == 200

    async def ready(self) -> bool:
        try:
            return (await self._http.get(self.url + "/readyz")).status_code == 200
        except httpx.TransportError:
            return False

    async def model_info(self, vocabulary: bool = False, version: str | None = None) -> dict:
        return (await self._send("GET", "/model", params=_model_params(vocabulary, version))).json()

    async def shadow_summary(self, model: str = "vadv2") -> dict:
        return (await self._send("GET", f"/v2/models/{model}/shadow")).json()
