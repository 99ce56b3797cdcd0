"""GrpcPlannerClient: /plan over gRPC (OIP v2's ModelInfer on the `<model>_plan` model), returning
the same Plan as PlannerClient. One HTTP/2 channel; the timeout is the call's deadline, which the
server takes as the request's. Retries as PlannerClient's: RESOURCE_EXHAUSTED and UNAVAILABLE
with backoff, honouring the server's retry-after. Needs the `grpc` extra (tritonclient[grpc],
whose stubs carry the protocol's messages).
"""

from __future__ import annotations

import json
import time

import grpc
from tritonclient.grpc import service_pb2 as pb

from .client import Plan, PlanCalls, RetryPolicy, build_plan_body
from .errors import DeadlineExceededError, OverloadedError, PlannerError, ServerError, ValidationError

SERVICE = "inference.GRPCInferenceService"
# gRPC status -> (the SDK's error, the HTTP status the server's envelope would have had)
ERRORS = {
    grpc.StatusCode.INVALID_ARGUMENT: (ValidationError, 422),
    grpc.StatusCode.NOT_FOUND: (ValidationError, 404),
    grpc.StatusCode.RESOURCE_EXHAUSTED: (OverloadedError, 429),
    grpc.StatusCode.UNAVAILABLE: (OverloadedError, 503),
    grpc.StatusCode.DEADLINE_EXCEEDED: (DeadlineExceededError, 504),
}


def _error(exc: grpc.RpcError, target: str) -> PlannerError:
    code = exc.code()
    trailing = dict(exc.trailing_metadata() or ())
    kind, status = ERRORS.get(code, (ServerError, 500))
    kw = dict(status=status, type_=trailing.get("vadv2-error-type"), field=trailing.get("vadv2-error-field"))
    message = f"{code.name} from {target}: {exc.details()}"
    if kind is OverloadedError:
        retry_after = trailing.get("retry-after")
        return OverloadedError(message, retry_after=float(retry_after) if retry_after else None, **kw)
    return kind(message, **kw)


class GrpcPlannerClient(PlanCalls):
    """Synchronous gRPC client with PlannerClient's plan() and plan_images(). Use as a context
    manager, or call close()."""

    def __init__(
        self,
        target: str = "127.0.0.1:8001",
        timeout: float = 10.0,
        retry: RetryPolicy | None = None,
        model: str = "vadv2",
    ):
        self.target, self.timeout, self.model = target, timeout, model
        self.retry = retry or RetryPolicy()
        self._channel = grpc.insecure_channel(
            target, options=[("grpc.max_receive_message_length", -1), ("grpc.max_send_message_length", -1)]
        )
        self._infer = self._channel.unary_unary(
            f"/{SERVICE}/ModelInfer",
            request_serializer=pb.ModelInferRequest.SerializeToString,
            response_deserializer=pb.ModelInferResponse.FromString,
        )
        self._ready = self._channel.unary_unary(
            f"/{SERVICE}/ServerReady",
            request_serializer=pb.ServerReadyRequest.SerializeToString,
            response_deserializer=pb.ServerReadyResponse.FromString,
        )

    def __enter__(self) -> GrpcPlannerClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._channel.close()

    def _plan(self, fields: dict) -> Plan:
        call = build_plan_body(**fields, binary=True)
        req = pb.ModelInferRequest(model_name=f"{self.model}_plan", id=fields.get("request_id") or "")
        req.inputs.add(name="request", datatype="BYTES", shape=[1])
        req.raw_input_contents.append(len(call.content).to_bytes(4, "little") + call.content)
        req.parameters["content_type"].string_param = call.headers["content-type"]
        for attempt in range(self.retry.attempts):
            try:
                resp = self._infer(req, timeout=self.timeout)
                return Plan.from_response(json.loads(resp.raw_output_contents[0][4:]))
            except grpc.RpcError as exc:
                error = _error(exc, self.target)
                if not isinstance(error, OverloadedError) or attempt == self.retry.attempts - 1:
                    raise error from None
                time.sleep(self.retry.delay(attempt, error.retry_after))
        raise AssertionError("unreachable")

    def ready(self) -> bool:
        try:
            return self._ready(pb.ServerReadyRequest(), timeout=self.timeout).ready
        except grpc.RpcError:
            return False
