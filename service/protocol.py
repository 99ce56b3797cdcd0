"""Every request and response schema of the service, and the one error envelope.

Arrays in JSON are either nested lists or {"b64": base64 of little-endian bytes, "shape": [...],
"dtype": "float32" | "uint8" | "bool" | ...}. Frames: ego frame, x forward, y left, metres,
seconds.

The models here describe every form the server accepts, so the OpenAPI document is the contract;
`schema.served_schema` then writes the served model's dimensions (group names, token width, navi classes,
image size, ...) into it, so a request that is valid against the live document is one the server
plans from. What JSON Schema cannot state (a mask as long as its tokens, a base64 buffer as long
as its shape) the server checks and answers 422 naming the field.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Discriminator,
    Field,
    Strict,
    Tag,
    WithJsonSchema,
    field_validator,
)

from vadv2.contract.manifest import Parity, PostSolver, Switching, TensorSpec
from vadv2.contract.post_solver import MAX_TOLERANCE_M, MIN_TOLERANCE_M, tolerance_problem

# Limits that are part of the contract: the server refuses beyond them, the schema says so.
MAX_TOKENS_PER_GROUP = 1024
MAX_INPUT_ABS = 1e4  # scene tokens and ego state: layer-normalised features and SI units, far below this
MAX_COORD_M = 1000.0  # candidate trajectory coordinates
REQUEST_ID_MAX = 128  # characters, the body's request_id and the X-Request-ID header alike
MAX_CONSISTENCY_WEIGHT = 100.0  # per metre: beyond it every plan but the previous one is ruled out

# The post-solver's tolerance is 0 (off) or within its range: two intervals, which ge/le cannot state.
REFINE_TOLERANCE_SCHEMA = {
    "anyOf": [
        {"type": "number", "enum": [0]},
        {"type": "number", "minimum": MIN_TOLERANCE_M, "maximum": MAX_TOLERANCE_M},
        {"type": "null"},
    ]
}

# Strict: a JSON number (int or float), never a bool or a numeric string; an integer literal too
# large for a float is refused as "not a valid number" instead of overflowing later.
Number = Annotated[float, Strict()]
Flag = Annotated[bool, Strict()]


def _json_integer(value: Any) -> Any:
    # pydantic's lax int would read true as 1 and "5" as 5: a navi of true became class 1.
    if isinstance(value, (bool, str, bytes)):
        raise ValueError("must be a JSON integer, not a boolean or a string")
    return value


# Integers are otherwise lax: JSON Schema counts 47.0 as an integer, so the server must too (47.5
# is refused).
Integer = Annotated[int, BeforeValidator(_json_integer)]
# The bounds before the validator: after it, pydantic writes them into the JSON schema as "ge" and
# "le", which JSON Schema does not know, instead of "minimum" and "maximum".
Pixel = Annotated[int, Field(ge=0, le=255), BeforeValidator(_json_integer)]
Count = Annotated[int, Field(ge=0), BeforeValidator(_json_integer)]


class Request(BaseModel):
    model_config = ConfigDict(extra="forbid")


class B64Tensor(Request):
    """A tensor as base64 of its little-endian bytes, row-major."""

    b64: str = Field(description="base64 of len = prod(shape) * itemsize bytes")
    shape: list[Count] = Field(max_length=8)
    dtype: Literal["float32", "float64", "float16", "int64", "int32", "uint8", "bool"]


Tokens = Annotated[list[list[Number]] | B64Tensor, Field(description="(M, D) float32 scene tokens")]
Mask = Annotated[list[Flag] | B64Tensor, Field(description="(M,) bool, True = real token")]
Trajectories = Annotated[list[list[list[Number]]] | B64Tensor, Field(description="(K, T, 2) metres")]
PreviousPlan = Annotated[list[list[Number]] | B64Tensor, Field(description="(M, 3) rows of t s, x m, y m")]
ImageStack = Annotated[
    list[list[list[Pixel]]] | B64Tensor | list[str],
    Field(description="a (history, H, W) uint8 array, or one base64 PNG/JPEG per frame, oldest first"),
]


class PlanOptions(Request):
    top_k: Integer = Field(
        5, ge=1, description="number of ranked trajectories to return (bounded by the server's max_top_k)"
    )
    return_distribution: Flag = Field(
        False, description="also return the probability of every vocabulary entry"
    )
    confidence_threshold: Number | None = Field(
        None,
        ge=0,
        le=1,
        description="override the server's fallback threshold (must lie in the server's allowed range)",
    )
    deadline_ms: Number | None = Field(
        None,
        gt=0,
        allow_inf_nan=False,  # an infinite deadline would hold a queue slot forever
        description="give up (504) if not answered within this many ms of arrival",
    )
    request_id: str | None = Field(
        None, max_length=REQUEST_ID_MAX, description="echoed in the response and logs; generated when absent"
    )
    model_version: str | None = Field(
        None,
        min_length=1,
        max_length=64,
        description="the served version to plan with (GET /model lists them); absent: the newest serving one",
    )
    consistency_weight: Number | None = Field(
        None,
        ge=0,
        le=MAX_CONSISTENCY_WEIGHT,
        description="per metre: rank by p * exp(-weight * d), d the mean distance to previous_plan at its times "
        "(0 or absent: by p alone); probabilities and the confidence stay the model's",
    )
    refine_tolerance: Annotated[Number | None, WithJsonSchema(REFINE_TOLERANCE_SCHEMA)] = Field(
        None,
        description="metres: also return `refined`, the top-1 trajectory after the post-solver: the least-jerk "
        "motion from ego_state's speed and acceleration near the top-1's waypoints, where this distance from "
        f"a waypoint costs as much as 1 m/s^3 of jerk held for a second; 0 or {MIN_TOLERANCE_M:g} to "
        f"{MAX_TOLERANCE_M:g} (absent: the model's own, GET /model `post_solver`; 0: no refinement)",
    )

    @field_validator("refine_tolerance")
    @classmethod
    def _tolerance(cls, v: float | None) -> float | None:
        if v is not None and (problem := tolerance_problem(v)):
            raise ValueError(problem)
        return v


class SceneGroupInput(Request):
    tokens: Tokens = Field(description="(M, D) float32 scene tokens of this group")
    mask: Mask | None = Field(None, description="(M,) bool, True = real token; all True when omitted")


class PlanInputs(PlanOptions):
    navi: str | Integer | list[Number] = Field(
        description="navigation command: class name, class index, or one-hot vector"
    )
    ego_state: dict[str, Number] | list[Number] = Field(
        description="ego state: named fields (GET /model) or a vector in that order"
    )
    candidates: Trajectories | None = Field(
        None, description="(K, T, 2) extra trajectories to score beside the vocabulary"
    )
    previous_plan: PreviousPlan | None = Field(
        None,
        description="(M, 3) rows of t (s from now), x, y (m, the current ego frame): the plan being driven, "
        "for consistency_weight",
    )


class ScenePlanRequest(PlanInputs):
    """Plan from an encoded scene: `scene` (per group) or `scene_tokens` (ungrouped)."""

    scene: dict[str, SceneGroupInput] | None = Field(
        None, description="scene tokens per group (names and D from GET /model), e.g. map, agent, image"
    )
    scene_tokens: Tokens | None = Field(
        None,
        description="ungrouped (M, D) tokens: split into groups by the manifest's default group sizes, in cascade order",
    )
    scene_mask: Mask | None = Field(None, description="(M,) bool mask for scene_tokens")


class ImagePlanRequest(PlanInputs):
    """Plan from sensor images (the encoder runs first)."""

    images: ImageStack
    rule_filter: Flag = Field(
        False,
        description="rule-based wrapper: drop trajectories that hit the encoder's predicted agents (along their "
        "most likely motion) or leave its predicted lanes before ranking",
    )
    conflict_threshold: Number | None = Field(
        None,
        ge=0,
        le=1,
        description="fall back when the confidence's conflict mass exceeds this (1: never); absent: the "
        "server's conflict_threshold",
    )


def _plan_form(value: Any) -> str:
    return "sensor_images" if isinstance(value, dict) and "images" in value else "encoded_scene"


# A JSON /plan body: exactly one of the two input forms (oneOf in the OpenAPI document).
PlanBody = Annotated[
    Annotated[ScenePlanRequest, Tag("encoded_scene")] | Annotated[ImagePlanRequest, Tag("sensor_images")],
    Discriminator(_plan_form),
]
PLAN_FORMS = ("encoded_scene", "sensor_images")  # the tags pydantic puts first in an error's loc


class PlanRequest(PlanOptions):
    """A request whose tensors travel beside it: the fields of a safetensors /plan body (its
    __metadata__, each value a JSON text or a plain string; navi and ego_state may come as tensors
    instead), and of in-process callers that hand `decode` their arrays."""

    navi: str | Integer | list[Number] | None = None
    ego_state: dict[str, Number] | list[Number] | None = None
    rule_filter: Flag = False
    conflict_threshold: Number | None = Field(None, ge=0, le=1)


class Waypoint(BaseModel):
    t: float = Field(description="seconds from now")
    x: float = Field(description="metres forward")
    y: float = Field(description="metres left")


class RankedTrajectory(BaseModel):
    rank: int = Field(description="1 = most probable")
    source: Literal["vocabulary", "candidate"]
    index: int = Field(description="vocabulary index, or candidate position in the request")
    probability: float
    waypoints: list[Waypoint]


class Confidence(BaseModel):
    top1: float = Field(description="probability of the best trajectory")
    margin: float = Field(description="top-1 minus top-2 probability")
    normalized_entropy: float = Field(
        description="entropy of the distribution / log(N): 0 certain, 1 uniform"
    )
    conflict: float | None = Field(
        default=None,
        description="probability mass of the 256 most probable trajectories that conflict with the scene "
        "encoder's own predicted agents or lanes (0 clear, 1 every likely plan conflicts), over the "
        "distribution the ranking follows (with consistency_weight, p * exp(-weight * d) normalised); "
        "image requests only, null for scene-token requests",
    )


class Decision(BaseModel):
    use: Literal["learned", "fallback"] = Field(
        description="which planner drives: learned (the top-1 trajectory) or fallback (hand over to the rule-based planner)"
    )
    threshold: float
    conflict_threshold: float | None = Field(
        None,
        description="the conflict mass above which the decision is fallback (image requests); null for "
        "scene-token requests",
    )
    reason: str


class RuleFilterReport(BaseModel):
    dropped: int = Field(description="vocabulary entries and candidates removed as conflicting")
    kept: int = Field(description="trajectories left to rank")
    all_conflicting: bool = Field(
        description="every trajectory conflicts: the unfiltered ranking is returned and the decision is fallback"
    )


class ModelRef(BaseModel):
    name: str
    version: str
    checksum: str


class Timings(BaseModel):
    queue_ms: float
    decode_ms: float
    encoder_ms: float = Field(description="0 for an encoded scene")
    planner_ms: float
    encode_ms: float
    total_ms: float
    batch_size: int = Field(description="requests in the micro-batch this one ran in")


class PlanResponse(BaseModel):
    request_id: str
    trajectories: list[RankedTrajectory]
    confidence: Confidence
    decision: Decision
    model: ModelRef
    timings: Timings
    refined: list[Waypoint] | None = Field(
        None,
        description="the top-1 trajectory after the post-solver, at the same times, where a refine_tolerance "
        "applies (the request's, else the model's): what to drive where the decision is learned",
    )
    distribution: list[float] | None = Field(
        None, description="probability per vocabulary entry, when asked for"
    )
    rule_filter: RuleFilterReport | None = Field(
        None, description="when the rule-based wrapper was asked for"
    )


class ErrorBody(BaseModel):
    code: int = Field(description="HTTP status")
    type: str = Field(
        description="validation_error, overloaded, deadline_exceeded, not_ready, payload_too_large, internal_error, ..."
    )
    message: str
    field: str | None = Field(None, description="the offending input, for validation errors")
    request_id: str | None = None


class ErrorEnvelope(BaseModel):
    error: ErrorBody


class V2Error(BaseModel):
    """The envelope on /v2 routes, in the Open Inference Protocol's form: `error` is the message
    (tritonclient and KServe clients read it as a string); the envelope's other fields beside it."""

    error: str
    code: int = Field(description="HTTP status")
    type: str
    field: str | None = None
    request_id: str | None = None


class GroupSpec(BaseModel):
    name: str
    default_size: int
    d_model: int


class ModelSummary(BaseModel):
    name: str
    version: str
    checksum: str
    vocabulary_size: int
    num_waypoints: int
    dt: float
    navi_classes: list[str]
    ego_state_fields: list[str]
    scene_groups: list[GroupSpec]
    image_shape: list[int] = Field(description="(history, H, W) uint8 sensor stack")
    config: dict = Field(description="the model's VADv2Config (sensor layout, vocabulary and decoder sizes)")
    planner_inputs: list[TensorSpec]
    encoder_inputs: list[TensorSpec]
    planner_variant: str = Field(
        description="the planner graph being served: fp32, or a variant that passed its parity gate"
    )
    execution_provider: str = Field(description="the onnxruntime execution provider: cpu, cuda or tensorrt")
    parity: Parity = Field(
        description="the exporter's figures: each graph against PyTorch, and the variants' gate checks"
    )
    vocabulary: list | None = Field(None, description="(N, T, 2) trajectories, with ?vocabulary=true")
    versions: list[VersionSummary] = Field(description="every served version of this model")
    switching: Switching = Field(
        description="the rule this version's plans are decided by where a request sets none: the "
        "server's settings where given, else the model's own (its manifest's)"
    )
    post_solver: PostSolver = Field(
        description="the refine_tolerance this version's top-1 is refined with where a request names none "
        "(its manifest's; 0: only when asked)"
    )


class VersionSummary(BaseModel):
    version: str
    checksum: str
    role: Literal["serving", "shadow"] = Field(
        description="serving: takes requests that name no version when newest; shadow: plans beside the primary"
    )
    default: bool = Field(description="answers requests that name no version")
    planner_variant: str
    load_seconds: float = Field(description="verification, session creation and warm-up")


class Health(BaseModel):
    status: str


class ShadowSummary(BaseModel):
    """The shadow version against the primary over the requests both planned since the pair was set."""

    model_name: str
    primary_version: str | None
    shadow_version: str | None
    compared: int = Field(description="requests both versions planned")
    dropped: dict[str, int] = Field(
        description="shadow requests not run: load (the primary had work queued, or the shadow queue was full), "
        "incompatible (the versions take different inputs)"
    )
    failed: int = Field(description="shadow requests that raised or gave non-finite scores")
    top1_agreement: float | None = Field(
        description="share of requests whose top-1 trajectories are the same"
    )
    top5_overlap: float | None = Field(description="mean share of the shadow's top 5 in the primary's top 5")
    mean_abs_top1_p_delta: float | None = Field(description="mean |top-1 probability, primary - shadow|")
    decision_flip_rate: float | None = Field(
        description="share of requests whose learned/fallback decision differs"
    )
    mean_top1_distance_m: float | None = Field(description="mean waypoint distance between the top-1 plans")
    latency_p50_ms: float | None = Field(description="shadow queue + run time, last 1024 requests")
    latency_p99_ms: float | None


class RepositoryIndexEntry(BaseModel):
    """One version folder of the repository (Triton's index entry)."""

    name: str
    version: str
    state: Literal["READY", "UNAVAILABLE"]
    reason: str = ""


class RepositoryLoadParameters(BaseModel):
    model_config = {"extra": "allow"}  # tritonclient's config/file parameters: refused by name below

    unload_dependents: bool = False


class RepositoryRequest(BaseModel):
    parameters: RepositoryLoadParameters | None = None


# Open Inference Protocol v2 (KServe / Triton) -------------------------------------------------


class V2Tensor(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str
    shape: list[int]
    datatype: str = Field(description="BOOL, UINT8, INT32, INT64, FP16, FP32, FP64")
    parameters: dict[str, Any] | None = None
    data: list[Any] | None = Field(
        None, description="row-major flattened (or nested) values; absent with binary_data_size"
    )


# The planner outputs a v2 request may ask for by name.
V2OutputName = Literal["logits", "probabilities", "candidate_logits", "candidate_probabilities"]


class V2OutputParameters(BaseModel):
    # Other keys are the protocol's extensions, accepted as Triton accepts them.
    model_config = ConfigDict(extra="allow")
    binary_data: Flag = Field(
        False, description="return this output as raw bytes after the JSON header (binary tensor extension)"
    )


class V2RequestedOutput(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: V2OutputName
    parameters: V2OutputParameters | None = None


class V2InferRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    id: str | None = Field(None, max_length=REQUEST_ID_MAX, description="echoed in the response")
    parameters: dict[str, Any] | None = None
    inputs: list[V2Tensor]
    outputs: list[V2RequestedOutput] | None = None


class V2InferResponse(BaseModel):
    model_name: str
    model_version: str
    id: str | None = None
    parameters: dict[str, Any] | None = None
    outputs: list[V2Tensor]


class V2TensorMeta(BaseModel):
    name: str
    datatype: str
    shape: list[int]


class V2ServerMetadata(BaseModel):
    name: str
    version: str
    extensions: list[str]


class V2ModelMetadata(BaseModel):
    name: str
    versions: list[str]
    platform: str
    inputs: list[V2TensorMeta]
    outputs: list[V2TensorMeta]
