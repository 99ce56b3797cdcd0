"""The service's own routes: /plan, health, /model and /metrics (OIP v2 is in v2.py)."""

from __future__ import annotations

import logging
import time
from typing import Annotated

from fastapi import APIRouter, Query, Request
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from vadv2.contract.features import InputError

from .decoding import SAFETENSORS, decode_plan_body
from .errors import ServiceError, error_response
from .pipeline import switching
from .protocol import GroupSpec, Health, ModelSummary, PlanResponse, VersionSummary
from .state import StateDep

log = logging.getLogger("vadv2.service")
router = APIRouter()


@router.post(
    "/plan",
    response_model=PlanResponse,
    response_model_exclude_none=True,
    openapi_extra={
        "requestBody": {
            "content": {
                "application/json": {"schema": {"$ref": "#/components/schemas/PlanBody"}},
                SAFETENSORS: {
                    "schema": {"type": "string", "format": "binary"},
                    "description": "safetensors: tensors named as the JSON fields (or <group>_tokens/_mask), no "
                    "others; the PlanRequest fields as JSON strings in __metadata__",
                },
            },
            "required": True,
        }
    },
)
async def plan(request: Request, st: StateDep) -> Response:
    """Plan from an encoded scene or from sensor images."""
    arrival = time.monotonic()
    ctype = request.headers.get("content-type", "application/json").split(";")[0].strip().lower()
    with st.hold() as snap:
        job = await st.decode(request, snap, decode_plan_body, ctype, arrival)
        [(row, started)] = await st.run(request, snap, [job], "scene")
        response = st.answer(snap, job, row, started)
    # Serialised here, once: returning the model would make FastAPI validate it again.
    return Response(response.model_dump_json(exclude_none=True), media_type="application/json")


@router.get("/healthz", response_model=Health)
async def healthz() -> Health:
    """Liveness: the process answers."""
    return Health(status="alive")


@router.get("/readyz", response_model=Health)
async def readyz(st: StateDep):
    """Readiness: a version of the /plan model is loaded and warmed up."""
    snap = st.catalog.current
    if not st.ready or snap is None or not snap.lineup.infos:
        return error_response(503, "not_ready", "model is loading or shutting down", retry_after=1)
    return Health(status="ready")


@router.get("/model", response_model=ModelSummary, response_model_exclude_none=True)
async def model(
    st: StateDep,
    vocabulary: Annotated[bool, Query(description="include the (N, T, 2) vocabulary")] = False,
    version: Annotated[
        str | None, Query(description="a served version (default: the one /plan uses)")
    ] = None,
):
    """The /plan model: its served versions, and one version's identity, inputs and their units,
    and optionally vocabulary."""
    snap = st.catalog.current
    if snap is None:
        raise ServiceError(503, "not_ready", "model is loading", retry_after=1)
    try:
        name, version, _ = snap.lineup.pick(None, version, "version")
    except InputError as exc:
        raise ServiceError.from_input(exc) from None
    served = snap.get(name, version)
    info = served.info
    m = info.manifest
    default = snap.lineup.defaults[info.name]
    versions = [
        VersionSummary(
            version=v,
            checksum=s.info.checksum,
            role=s.role,
            default=v == default,
            planner_variant=s.engine.planner_variant,
            load_seconds=round(s.load_seconds, 3),
        )
        for v in snap.lineup.infos[info.name]
        for s in [snap.get(info.name, v)]
    ]
    return ModelSummary(
        name=info.name,
        version=info.version,
        checksum=info.checksum,
        vocabulary_size=len(info.vocabulary),
        num_waypoints=info.vocabulary.shape[1],
        dt=info.dt,
        navi_classes=list(info.spec.navi_classes),
        ego_state_fields=list(info.spec.ego_state_fields),
        scene_groups=[GroupSpec(name=g, default_size=s, d_model=info.d_model) for g, s in info.groups],
        image_shape=list(info.spec.image_shape),
        config=m.config.to_dict(),
        planner_inputs=m.planner.inputs,
        encoder_inputs=m.encoder.inputs,
        planner_variant=served.engine.planner_variant,
        execution_provider=served.engine.provider,
        parity=m.parity,
        vocabulary=info.vocabulary.tolist() if vocabulary else None,
        versions=versions,
        switching=switching(m.switching, st.settings),
        post_solver=m.post_solver,
    )


@router.get("/metrics", include_in_schema=False)
async def metrics(st: StateDep):
    st.metrics.queue_depth.set(st.queue_depth())
    return Response(generate_latest(st.metrics.registry), media_type=CONTENT_TYPE_LATEST)
