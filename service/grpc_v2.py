"""Open Inference Protocol v2 over gRPC: KServe's `inference.GRPCInferenceService` (ServerLive,
ServerReady, ModelReady, ServerMetadata, ModelMetadata, ModelInfer), so tritonclient.grpc and
KServe gRPC clients plan unchanged. The other RPCs of Triton's superset answer UNIMPLEMENTED.

The messages are the ones tritonclient ships (`tritonclient.grpc.service_pb2`, Triton's
`grpc_service.proto`, whose `inference` package carries KServe's messages with the same names and
field numbers): the client callers use is then the wire format by construction, and the stubs
are maintained against protobuf releases by their authors, not regenerated here.

The server runs on the event loop of the HTTP server, and a ModelInfer goes through the same
State.decode -> State.run -> encode as /plan and HTTP v2: the same checks and limits (the message's
bytes count in the body budget; large messages decode in the decode workers), the same queue,
batching and admission. The call's deadline is the request's deadline. ModelInfer's request is
taken as bytes, so the decode worker parses it; errors are the envelope's, as gRPC status codes.
"""

from __future__ import annotations

import asyncio
import logging
import time
import uuid

import grpc
import numpy as np
from google.protobuf.message import DecodeError
from tritonclient.grpc import service_pb2 as pb

from vadv2.contract.features import InputError

from .decoding import SAFETENSORS, decode_plan_body
from .errors import ServiceError, bounded
from .pipeline import PlanJob
from .protocol import REQUEST_ID_MAX
from .state import SERVED_VERSION, State
from .tensors import element_count
from .v2 import OUTPUTS, SERVER_NAME, SERVER_VERSION, input_dtype, model_metadata, plan_jobs

log = logging.getLogger("vadv2.service")

SERVICE = "inference.GRPCInferenceService"
# The typed `contents` field of each v2 datatype (FP16 has none: raw_input_contents only).
CONTENTS = {
    "BOOL": "bool_contents",
    "UINT8": "uint_contents",
    "INT32": "int_contents",
    "INT64": "int64_contents",
    "FP32": "fp32_contents",
    "FP64": "fp64_contents",
}
STATUS = {
    400: grpc.StatusCode.INVALID_ARGUMENT,
    404: grpc.StatusCode.NOT_FOUND,
    413: grpc.StatusCode.INVALID_ARGUMENT,
    415: grpc.StatusCode.INVALID_ARGUMENT,
    422: grpc.StatusCode.INVALID_ARGUMENT,
    429: grpc.StatusCode.RESOURCE_EXHAUSTED,
    500: grpc.StatusCode.INTERNAL,
    503: grpc.StatusCode.UNAVAILABLE,
    504: grpc.StatusCode.DEADLINE_EXCEEDED,
}


def decode_grpc_infer(body: bytes, arrival: float, deadline: float, *, lineup, settings):
    """A serialised ModelInferRequest -> (request id, requested outputs, one PlanJob per batch
    row). Runs in a decode worker for large messages."""
    try:
        req = pb.ModelInferRequest.FromString(body)
    except DecodeError:
        raise InputError(None, "the message is not a ModelInferRequest", 400, "bad_request") from None
    name, plan = resolve(lineup, req.model_name)
    if plan:
        return None, None, [_plan_job(req, name, arrival, deadline, lineup, settings)]
    name, version, info = lineup.pick(name, req.model_version)
    if len(req.id) > REQUEST_ID_MAX:
        raise InputError("id", f"at most {REQUEST_ID_MAX} characters")
    wanted = [o.name for o in req.outputs] or list(OUTPUTS)
    unknown = sorted(set(wanted) - set(OUTPUTS))
    if unknown or len(set(wanted)) != len(wanted):
        raise InputError("outputs", f"each of {list(OUTPUTS)} at most once; got {wanted}")
    tensors = _inputs(req, settings.max_body_bytes)
    request_id = req.id or None
    return (
        request_id,
        wanted,
        plan_jobs(info, (name, version), settings, tensors, request_id, arrival, deadline),
    )


def resolve(lineup, name: str) -> tuple[str, bool]:
    """(the served model, whether `name` is its /plan model), or a 404 InputError."""
    if name not in lineup.infos and name.endswith(PLAN_SUFFIX) and name[: -len(PLAN_SUFFIX)] in lineup.infos:
        return name[: -len(PLAN_SUFFIX)], True
    if name not in lineup.infos and lineup.infos:
        served = sorted(lineup.infos) + [plan_model(n) for n in sorted(lineup.infos)]
        raise InputError(
            "model_name", f"unknown model {name!r}; this server serves {served}", 404, "not_found"
        )
    return name, False


PLAN_SUFFIX = "_plan"


def plan_model(name: str) -> str:
    """The /plan request as an OIP model: one BYTES input `request` (the /plan body), one BYTES
    output `response` (the /plan response's JSON), so a gRPC caller gets what /plan answers."""
    return f"{name}{PLAN_SUFFIX}"


def _bytes_element(raw: bytes) -> bytes:
    """One BYTES element as the protocol lays it out raw: a 4-byte little-endian length, then the bytes."""
    if len(raw) < 4 or int.from_bytes(raw[:4], "little") != len(raw) - 4:
        raise InputError("request", "raw_input_contents[0] must be one BYTES element (4-byte length + bytes)")
    return raw[4:]


def _plan_job(req, name: str, arrival: float, deadline: float, lineup, settings) -> PlanJob:
    names = [t.name for t in req.inputs]
    if names != ["request"] or req.inputs[0].datatype != "BYTES" or list(req.inputs[0].shape) != [1]:
        raise InputError(
            "inputs", f"{req.model_name} takes one input: request, BYTES, shape [1]; got {names}"
        )
    if req.raw_input_contents:
        body = _bytes_element(req.raw_input_contents[0])
    elif len(req.inputs[0].contents.bytes_contents) == 1:
        body = req.inputs[0].contents.bytes_contents[0]
    else:
        raise InputError("request", "needs its one element in raw_input_contents or contents.bytes_contents")
    param = req.parameters.get("content_type")
    ctype = param.string_param if param is not None else SAFETENSORS
    job = decode_plan_body(body, ctype, arrival, name, req.model_version, lineup=lineup, settings=settings)
    job.deadline = min(job.deadline, deadline)  # the call's deadline bounds the body's deadline_ms
    return job


def _inputs(req, max_elements: int) -> dict[str, np.ndarray]:
    raw = req.raw_input_contents
    # The protocol: raw_input_contents holds every input's bytes, in order, or is empty.
    if raw and len(raw) != len(req.inputs):
        raise InputError(
            "raw_input_contents", f"holds {len(raw)} entries for {len(req.inputs)} inputs; one per input"
        )
    out = {}
    for i, t in enumerate(req.inputs):
        dtype = input_dtype(out, t.name, t.datatype)
        shape = list(t.shape)
        count = element_count(t.name, shape, max_elements)
        field = CONTENTS.get(t.datatype)
        typed = getattr(t.contents, field) if field else ()
        if raw:
            if t.HasField("contents"):
                raise InputError(t.name, "has contents beside raw_input_contents; send one or the other")
            nbytes = count * np.dtype(dtype).itemsize
            if len(raw[i]) != nbytes:
                raise InputError(
                    t.name,
                    f"raw_input_contents[{i}] holds {len(raw[i])} bytes; shape {shape} of {t.datatype} is {nbytes}",
                )
            arr = np.frombuffer(raw[i], dtype=dtype).reshape(shape)
        else:
            if field is None:
                raise InputError(t.name, f"{t.datatype} is sent in raw_input_contents only")
            if len(typed) != count:
                raise InputError(
                    t.name, f"contents.{field} holds {len(typed)} values; shape {shape} needs {count}"
                )
            arr = np.array(typed, dtype=dtype).reshape(shape)
        out[t.name] = arr
    return out


def _encode(info, request_id: str | None, outputs: dict[str, np.ndarray], wanted: list[str]):
    resp = pb.ModelInferResponse(model_name=info.name, model_version=info.version, id=request_id or "")
    for name in wanted:
        arr = np.ascontiguousarray(outputs[name], dtype="<f4")
        resp.outputs.add(name=name, datatype="FP32", shape=arr.shape)
        resp.raw_output_contents.append(arr.tobytes())
    return resp


def _details(exc: ServiceError) -> str:
    message = exc.message
    if exc.field and not message.startswith(exc.field):
        message = f"{exc.field}: {message}"
    return bounded(message)


class InferenceService:
    """The RPCs. Each answers its response message or aborts the call with the error's status."""

    def __init__(self, state: State):
        self.state = state

    def _info(self, name: str, version: str = ""):
        """(the snapshot, the version's info, whether `name` is the /plan model)."""
        snap = self.state.catalog.current
        if snap is None:
            raise ServiceError(503, "not_ready", "model is loading", retry_after=1)
        try:
            model, plan = resolve(snap.lineup, name)
            model, version, _ = snap.lineup.pick(model, version)
            return snap, snap.get(model, version).info, plan
        except InputError as exc:
            raise ServiceError.from_input(exc) from None

    async def server_live(self, request, context):
        return pb.ServerLiveResponse(live=True)

    async def server_ready(self, request, context):
        return pb.ServerReadyResponse(ready=self.state.ready)

    async def model_ready(self, request, context):
        self._info(request.name, request.version)
        return pb.ModelReadyResponse(ready=self.state.ready)

    async def server_metadata(self, request, context):
        return pb.ServerMetadataResponse(name=SERVER_NAME, version=SERVER_VERSION, extensions=[])

    async def model_metadata(self, request, context):
        snap, info, plan = self._info(request.name, request.version)
        versions = [request.version] if request.version else list(snap.lineup.infos[info.name])
        if plan:
            tensor = pb.ModelMetadataResponse.TensorMetadata
            return pb.ModelMetadataResponse(
                name=request.name,
                versions=versions,
                platform="vadv2_plan",
                inputs=[tensor(name="request", datatype="BYTES", shape=[1])],
                outputs=[tensor(name="response", datatype="BYTES", shape=[1])],
            )
        meta = model_metadata(info, versions)
        return pb.ModelMetadataResponse(
            name=meta.name,
            versions=meta.versions,
            platform=meta.platform,
            inputs=[pb.ModelMetadataResponse.TensorMetadata(**t.model_dump()) for t in meta.inputs],
            outputs=[pb.ModelMetadataResponse.TensorMetadata(**t.model_dump()) for t in meta.outputs],
        )

    async def model_infer(self, body: bytes, context):
        arrival = time.monotonic()
        st = self.state
        remaining = context.time_remaining()  # None: the caller set no deadline
        deadline = arrival + (st.settings.deadline_ms / 1000.0 if remaining is None else remaining)
        with st.hold() as snap:
            request_id, wanted, jobs = await st.decode(body, snap, decode_grpc_infer, arrival, deadline)
            info = snap.get(jobs[0].model, jobs[0].version).info
            if wanted is None:  # the /plan model
                [(row, started)] = await st.run(None, snap, jobs, "scene")
                answer = st.answer(snap, jobs[0], row, started).model_dump_json(exclude_none=True).encode()
                resp = pb.ModelInferResponse(
                    model_name=plan_model(info.name), model_version=info.version, id=jobs[0].request_id
                )
                resp.outputs.add(name="response", datatype="BYTES", shape=[1])
                resp.raw_output_contents.append(len(answer).to_bytes(4, "little") + answer)
                return resp
            rows = [row for row, _ in await st.run(None, snap, jobs, "inputs")]
        outputs = {k: np.stack([r[k] for r in rows]) for k in OUTPUTS}
        return _encode(info, request_id, outputs, wanted)


# Not timed, as their HTTP twins are not: probes would swamp the request-duration histogram.
UNTIMED = {"ServerLive", "ServerReady"}
RPCS = {
    "ServerLive": ("server_live", pb.ServerLiveRequest, pb.ServerLiveResponse),
    "ServerReady": ("server_ready", pb.ServerReadyRequest, pb.ServerReadyResponse),
    "ModelReady": ("model_ready", pb.ModelReadyRequest, pb.ModelReadyResponse),
    "ServerMetadata": ("server_metadata", pb.ServerMetadataRequest, pb.ServerMetadataResponse),
    "ModelMetadata": ("model_metadata", pb.ModelMetadataRequest, pb.ModelMetadataResponse),
    "ModelInfer": ("model_infer", None, pb.ModelInferResponse),  # None: the handler takes bytes
}


def _handler(service: InferenceService, rpc: str, method: str):
    """One RPC with the service's error mapping, metrics (route = the gRPC method's path, status
    class = the HTTP status the error would have), and request ids in the log."""
    fn = getattr(service, method)
    route = f"/{SERVICE}/{rpc}"
    metrics = service.state.metrics

    async def call(request, context):
        start = time.perf_counter()
        status = 500
        try:
            response = await fn(request, context)
            status = 200
            return response
        except ServiceError as exc:
            status = exc.status
            metadata = [("vadv2-error-type", exc.type)]
            if exc.field:
                metadata.append(("vadv2-error-field", bounded(exc.field, 200)))
            if exc.retry_after is not None:
                metadata.append(("retry-after", str(max(1, round(exc.retry_after)))))
            await context.abort(
                STATUS.get(exc.status, grpc.StatusCode.UNKNOWN), _details(exc), tuple(metadata)
            )
        except asyncio.CancelledError:
            # gRPC cancelled the call: its deadline passed (a 504's worth), or the client went away.
            remaining = context.time_remaining()
            status = 504 if remaining is not None and remaining <= 0 else 499
            if status == 499:
                metrics.client_disconnects.labels(route).inc()
            raise
        except Exception:
            request_id = uuid.uuid4().hex
            log.exception("internal error", extra={"request_id": request_id, "path": route})
            await context.abort(
                grpc.StatusCode.INTERNAL,
                f"internal error; the traceback is in the server log (request_id {request_id})",
            )
        finally:
            if rpc not in UNTIMED and status != 499:
                metrics.request_duration.labels(route, f"{status // 100}xx", SERVED_VERSION.get()).observe(
                    time.perf_counter() - start
                )

    return call


def build_server(state: State) -> grpc.aio.Server:
    """The gRPC server, on the running event loop, listening on settings.host:grpc_port. A message
    over max_body_bytes is refused by gRPC itself (RESOURCE_EXHAUSTED) before it is read whole."""
    settings = state.settings
    service = InferenceService(state)
    server = grpc.aio.server(
        options=[
            ("grpc.max_receive_message_length", settings.max_body_bytes),
            ("grpc.max_send_message_length", -1),
            ("grpc.so_reuseport", 0),  # a second server on the same port fails to start, as HTTP's does
        ],
        # Calls beyond what the queue and the decode queue could hold would be refused there;
        # refusing them here bounds the messages gRPC buffers for calls that cannot be served.
        maximum_concurrent_rpcs=settings.max_queue_size + settings.max_decode_queue + 8,
    )
    handlers = {
        rpc: grpc.unary_unary_rpc_method_handler(
            _handler(service, rpc, method),
            request_deserializer=None if request_type is None else request_type.FromString,
            response_serializer=response_type.SerializeToString,
        )
        for rpc, (method, request_type, response_type) in RPCS.items()
    }
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE, handlers),))
    address = f"{settings.host}:{settings.grpc_port}"
    try:
        server.add_insecure_port(address)
    except RuntimeError as exc:
        raise OSError(f"cannot listen for gRPC on {address} ({exc}); allow_grpc=false turns it off") from None
    return server
