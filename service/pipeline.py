"""The request pipeline's paired verbs: decode a request into a PlanJob, collate jobs into a batch
and run the graphs (here), and encode each job's response (`response.py`). Plain functions over
plain data, so each is testable without a server."""

from __future__ import annotations

import math
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vadv2.contract.consistency import MAX_PREVIOUS_POINTS
from vadv2.contract.features import InputError
from vadv2.contract.manifest import Switching
from vadv2.contract.post_solver import missing_state_fields

from .engine import Engine, ModelInfo
from .protocol import (
    MAX_COORD_M,
    MAX_INPUT_ABS,
    MAX_TOKENS_PER_GROUP,
    B64Tensor,
    PlanOptions,
)
from .settings import Settings
from .tensors import from_image, from_json_value

FLOAT32_MAX = float(np.finfo(np.float32).max)


@dataclass
class PlanJob:
    request_id: str
    navi: np.ndarray  # (C,) float32
    ego_state: np.ndarray  # (E,) float32
    candidates: np.ndarray  # (K, T, 2) float32
    scene: dict[str, tuple[np.ndarray, np.ndarray]] | None  # group -> ((M, D) float32, (M,) bool)
    images: np.ndarray | None  # (history, H, W) uint8
    top_k: int
    threshold: float
    return_distribution: bool
    rule_filter: bool
    arrival: float  # time.monotonic()
    deadline: float  # time.monotonic() after which the job is not run
    decode_ms: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)
    previous_plan: np.ndarray | None = None  # (M, 3) float32 rows of (t s from now, x, y), ego frame
    consistency_weight: float = 0.0
    refine_tolerance: float = 0.0  # m; 0: no post-solver
    conflict_threshold: float | None = None  # image requests: fall back above this conflict mass
    model: str = ""  # the served model and version the job was decoded for
    version: str = ""

    @property
    def num_candidates(self) -> int:
        return len(self.candidates)


# ---------------------------------------------------------------------------------------- decode


def parse_array(
    name: str, value: Any, dtype: str, ndim: int, max_elements: int = 1 << 24, max_abs: float | None = None
) -> np.ndarray:
    if isinstance(value, B64Tensor):  # validated by pydantic; decoded (and shape-checked) here
        value = value.model_dump()
    # JSON numbers are read as float64 so that the range below is checked on the numbers as sent.
    read_as = "float64" if dtype == "float32" else dtype
    arr = value if isinstance(value, np.ndarray) else from_json_value(name, value, read_as, max_elements)
    if arr.ndim != ndim:
        raise InputError(name, f"expected {ndim} dimensions, got shape {list(arr.shape)}")
    if dtype == "bool":
        if arr.dtype != np.bool_:
            raise InputError(name, f"expected dtype bool, got {arr.dtype}")
    elif dtype == "uint8":
        if arr.dtype != np.uint8:
            raise InputError(name, f"expected dtype uint8, got {arr.dtype}")
    else:
        if arr.dtype.kind != "f":
            raise InputError(name, f"expected floating-point values, got {arr.dtype}")
        # One pass over the extremes checks both: NaN propagates through max and min, Inf is the
        # largest magnitude (every numpy call on this path pays for caches a planner run left cold).
        # Before the cast: float32 would round 10000.0004 to the limit itself, and 1e39 to Inf.
        extreme = max(float(arr.max(initial=0)), -float(arr.min(initial=0)))
        if not math.isfinite(extreme):
            raise InputError(name, "contains NaN or Inf")
        if max_abs is not None and extreme > max_abs:
            raise InputError(name, f"values beyond +-{max_abs:g}")
        if extreme > FLOAT32_MAX:
            raise InputError(name, "values beyond the float32 range")
        arr = arr.astype(np.float32, copy=False)
    return arr


def parse_scene_group(info: ModelInfo, name: str, tokens: Any, mask: Any) -> tuple[np.ndarray, np.ndarray]:
    t = parse_array(f"scene.{name}.tokens", tokens, "float32", 2, max_abs=MAX_INPUT_ABS)
    # M >= 1: a group without tokens has nothing for attention to attend to (onnxruntime fails).
    if t.shape[1] != info.d_model or not 1 <= t.shape[0] <= MAX_TOKENS_PER_GROUP:
        raise InputError(
            f"scene.{name}.tokens",
            f"expected shape (M, {info.d_model}) with 1 <= M <= {MAX_TOKENS_PER_GROUP}, got {list(t.shape)}",
        )
    m = np.ones(len(t), bool) if mask is None else parse_array(f"scene.{name}.mask", mask, "bool", 1)
    if m.shape != (len(t),):
        raise InputError(
            f"scene.{name}.mask", f"expected shape ({len(t)},) to match the tokens, got {list(m.shape)}"
        )
    return t, m


def _scene(
    info: ModelInfo, req: PlanOptions, arrays: dict[str, np.ndarray]
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    names = [g for g, _ in info.groups]
    grouped = {k[: -len("_tokens")] for k in arrays if k.endswith("_tokens") and k != "scene_tokens"}
    scene = getattr(req, "scene", None)
    flat = arrays.get("scene_tokens", getattr(req, "scene_tokens", None))
    if (scene is not None or grouped) and flat is not None:
        raise InputError(
            "scene_tokens", "send the scene either per group (scene) or ungrouped (scene_tokens)"
        )
    flat_mask = arrays.get("scene_mask", getattr(req, "scene_mask", None))
    group_masks = sorted(k for k in arrays if k.endswith("_mask") and k != "scene_mask")
    # A mask of the other form would be silently ignored, and a padded token read as real.
    if (scene is not None or grouped) and flat_mask is not None:
        raise InputError(
            "scene_mask", "goes with ungrouped scene_tokens; per-group masks go beside their group's tokens"
        )
    if flat is not None and group_masks:
        raise InputError(
            group_masks[0], "per-group masks go with per-group tokens; use scene_mask with scene_tokens"
        )
    if scene is not None or grouped:
        given = dict(scene or {})
        scene_names = set(given) | grouped
        if set(scene_names) != set(names):
            raise InputError("scene", f"expected exactly the groups {names}; got {sorted(scene_names)}")
        out = {}
        for g in names:
            if g in given:
                out[g] = parse_scene_group(info, g, given[g].tokens, given[g].mask)
            else:
                out[g] = parse_scene_group(info, g, arrays[f"{g}_tokens"], arrays.get(f"{g}_mask"))
        return out
    t, m = parse_scene_group(info, "scene_tokens", flat, flat_mask)
    total = sum(size for _, size in info.groups)
    if len(t) != total:
        raise InputError(
            "scene_tokens",
            f"ungrouped tokens must hold the default group sizes {dict(info.groups)} ({total} in all), got {len(t)}",
        )
    out, start = {}, 0
    for g, size in info.groups:
        out[g] = (t[start : start + size], m[start : start + size])
        start += size
    return out


def _images(info: ModelInfo, value: Any) -> np.ndarray:
    spec = info.spec
    if isinstance(value, list) and value and all(isinstance(v, str) for v in value):
        if len(value) != spec.image_history:
            raise InputError(
                "images", f"expected {spec.image_history} encoded frames (oldest first), got {len(value)}"
            )
        return np.stack(
            [from_image(f"images[{i}]", v, spec.image_height, spec.image_width) for i, v in enumerate(value)]
        )
    return spec.images(parse_array("images", value, "uint8", 3))


def parse_navi(info: ModelInfo, value: Any) -> np.ndarray:
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value.item()
    if isinstance(value, (list, np.ndarray)):
        v = parse_array("navi", value, "float32", 1)
        c = len(info.spec.navi_classes)
        if v.shape != (c,) or (v < 0).any() or abs(float(v.sum()) - 1.0) > 1e-3:
            raise InputError(
                "navi",
                f"a one-hot navi must have {c} non-negative entries summing to 1 ({list(info.spec.navi_classes)})",
            )
        return v
    return info.spec.navi(value)


def switching(own: Switching, settings: Settings) -> Switching:
    """The rule a model's plans are decided by where a request sets none: the server's settings
    where they are given, else the model's own (`own`: chosen with it, recorded in its manifest)."""
    given = {
        "confidence_threshold": settings.confidence_threshold,
        "conflict_threshold": settings.conflict_threshold,
    }
    return own.model_copy(update={k: v for k, v in given.items() if v is not None})  # Settings checked them


def decode(
    req: PlanOptions, arrays: dict[str, np.ndarray], info: ModelInfo, settings: Settings, arrival: float
) -> PlanJob:
    """A validated request (ScenePlanRequest or ImagePlanRequest from JSON, BinaryPlanFields +
    its tensors from safetensors) -> a PlanJob. Fields a form does not have read as None."""
    start = time.perf_counter()
    if req.top_k > settings.max_top_k:
        raise InputError("top_k", f"must be between 1 and {settings.max_top_k}")
    rule = switching(info.manifest.switching, settings)
    threshold = rule.confidence_threshold if req.confidence_threshold is None else req.confidence_threshold
    if (
        req.confidence_threshold is not None
        and not settings.threshold_min <= threshold <= settings.threshold_max
    ):
        raise InputError(
            "confidence_threshold",
            f"must lie within the server's range [{settings.threshold_min}, {settings.threshold_max}]",
        )
    has_scene = (
        getattr(req, "scene", None) is not None
        or getattr(req, "scene_tokens", None) is not None
        or any(k.endswith("_tokens") for k in arrays)
    )
    images = arrays.get("images", getattr(req, "images", None))
    has_images = images is not None
    if has_scene == has_images:
        raise InputError("scene", "send exactly one of an encoded scene (scene or scene_tokens) or images")
    masks = sorted(k for k in arrays if k.endswith("_mask")) or (
        ["scene_mask"] if getattr(req, "scene_mask", None) is not None else []
    )
    if has_images and masks:
        raise InputError(masks[0], "masks go with an encoded scene; images need none")
    rule_filter = getattr(req, "rule_filter", False)
    conflict_threshold = getattr(req, "conflict_threshold", None)
    if conflict_threshold is not None and not has_images:
        raise InputError(
            "conflict_threshold",
            "needs images: the conflict mass checks plans against the encoder's predicted agents and lanes",
        )
    if rule_filter and not has_images:
        raise InputError(
            "rule_filter",
            "needs images: it checks trajectories against the encoder's predicted agents and lanes",
        )
    ego_value = arrays.get("ego_state", req.ego_state)
    ego = info.spec.ego_state(ego_value)
    refine_tolerance = (
        info.manifest.post_solver.refine_tolerance if req.refine_tolerance is None else req.refine_tolerance
    )
    if refine_tolerance > 0 and (reason := missing_state_fields(info.spec.ego_state_fields)):
        raise InputError("refine_tolerance", reason)
    # The range is checked on the numbers as sent: float32 rounds 10000.0004 to the limit itself.
    sent = list(ego_value.values()) if isinstance(ego_value, dict) else ego_value
    if np.abs(np.asarray(sent, np.float64)).max(initial=0) > MAX_INPUT_ABS:
        raise InputError("ego_state", f"values beyond +-{MAX_INPUT_ABS:g}")
    t = info.vocabulary.shape[1]
    cand_value = arrays.get("candidates", getattr(req, "candidates", None))
    if cand_value is None or (isinstance(cand_value, list) and not cand_value):
        candidates = np.zeros((0, t, 2), np.float32)  # [] is no candidates, not a 1-d array
    else:
        candidates = parse_array("candidates", cand_value, "float32", 3, max_abs=MAX_COORD_M)
        if candidates.shape[1:] != (t, 2) or len(candidates) > settings.max_candidates:
            raise InputError(
                "candidates",
                f"expected shape (K, {t}, 2) with K <= {settings.max_candidates}, got {list(candidates.shape)}",
            )
    previous = arrays.get("previous_plan", getattr(req, "previous_plan", None))
    if previous is not None:
        previous = parse_array("previous_plan", previous, "float32", 2, max_abs=MAX_COORD_M)
        if previous.shape[1:] != (3,) or not 0 < len(previous) <= MAX_PREVIOUS_POINTS:
            raise InputError(
                "previous_plan",
                f"expected (M, 3) rows of t, x, y with 1 <= M <= {MAX_PREVIOUS_POINTS}, got {list(previous.shape)}",
            )
    deadline_ms = req.deadline_ms or settings.deadline_ms
    return PlanJob(
        request_id=req.request_id or uuid.uuid4().hex,
        navi=parse_navi(info, arrays.get("navi", req.navi)),
        ego_state=ego,
        candidates=candidates,
        scene=_scene(info, req, arrays) if has_scene else None,
        images=_images(info, images) if has_images else None,
        top_k=req.top_k,
        threshold=threshold,
        return_distribution=req.return_distribution,
        rule_filter=rule_filter,
        arrival=arrival,
        deadline=arrival + deadline_ms / 1000.0,
        decode_ms=(time.perf_counter() - start) * 1000.0,
        previous_plan=previous,
        consistency_weight=req.consistency_weight or 0.0,
        refine_tolerance=refine_tolerance,
        conflict_threshold=(rule.conflict_threshold if conflict_threshold is None else conflict_threshold)
        if has_images
        else None,
    )


# ----------------------------------------------------------------------------------- run a batch


def _pad(arrays: list[np.ndarray], fill: Any = 0) -> np.ndarray:
    """Stack (M_i, ...) arrays into (B, max M, ...), padding with `fill`."""
    if len(arrays) == 1:  # nothing to pad: a (1, M, ...) view, no copy
        return arrays[0][None]
    m = max(len(a) for a in arrays)
    out = np.full((len(arrays), m, *arrays[0].shape[1:]), fill, dtype=arrays[0].dtype)
    for i, a in enumerate(arrays):
        out[i, : len(a)] = a
    return out


def run_batch(engine: Engine, jobs: list[PlanJob]) -> list[dict[str, np.ndarray]]:
    """Runs one micro-batch (all jobs share K) and returns each job's rows of the outputs. Image
    jobs go through the encoder first (their rows also carry its agent_* / map_* predictions, for
    the rule filter); then every job's tokens are padded to the batch's longest group (padding is
    masked out, so it changes no score)."""
    info = engine.info
    encoder_ms = 0.0
    image_jobs = [j for j in jobs if j.images is not None]
    encoded: dict[int, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
    perception: dict[int, dict[str, np.ndarray]] = {}
    if image_jobs:
        start = time.perf_counter()
        out = engine.run_encoder(np.stack([j.images for j in image_jobs]))
        encoder_ms = (time.perf_counter() - start) * 1000.0
        for row, job in enumerate(image_jobs):
            encoded[id(job)] = {g: (out[f"{g}_tokens"][row], out[f"{g}_mask"][row]) for g, _ in info.groups}
            perception[id(job)] = {k: v[row] for k, v in out.items() if k.startswith(("agent_", "map_"))}
    scenes = [j.scene if j.scene is not None else encoded[id(j)] for j in jobs]
    feeds = {}
    for g, _ in info.groups:
        feeds[f"{g}_tokens"] = _pad([s[g][0] for s in scenes], 0.0)
        feeds[f"{g}_mask"] = _pad([s[g][1] for s in scenes], False)
    feeds["navi"] = np.stack([j.navi for j in jobs])
    feeds["ego_state"] = np.stack([j.ego_state for j in jobs])
    feeds["candidates"] = np.stack([j.candidates for j in jobs])
    start = time.perf_counter()
    result = engine.run_planner(feeds)
    planner_ms = (time.perf_counter() - start) * 1000.0
    rows = []
    for i, job in enumerate(jobs):
        job.timings.update(
            encoder_ms=encoder_ms if job.images is not None else 0.0,
            planner_ms=planner_ms,
            batch_size=len(jobs),
        )
        rows.append({**perception.get(id(job), {}), **{k: v[i] for k, v in result.items()}})
    return rows
