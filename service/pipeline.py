"""The request pipeline's paired verbs: decode a request into a PlanJob, collate jobs into a batch,
run the graphs, and encode each job's response. Plain functions over plain data, so each is
testable without a server."""

from __future__ import annotations

import math
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vadv2.contract.conflict import MAP_AHEAD, perceived_conflicts
from vadv2.contract.features import InputError

from .engine import Engine, ModelInfo
from .protocol import (
    MAX_COORD_M,
    MAX_INPUT_ABS,
    MAX_TOKENS_PER_GROUP,
    B64Tensor,
    Confidence,
    PlanOptions,
    PlanResponse,
)
from .settings import Settings
from .tensors import from_image, from_json_value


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

    @property
    def num_candidates(self) -> int:
        return len(self.candidates)


# ---------------------------------------------------------------------------------------- decode


def parse_array(
    name: str, value: Any, dtype: str, ndim: int, max_elements: int = 1 << 24, max_abs: float | None = None
) -> np.ndarray:
    if isinstance(value, B64Tensor):  # validated by pydantic; decoded (and shape-checked) here
        value = value.model_dump()
    arr = value if isinstance(value, np.ndarray) else from_json_value(name, value, dtype, max_elements)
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
        arr = arr.astype(np.float32, copy=False)
        # One pass over the extremes checks both: NaN propagates through max and min, Inf is the
        # largest magnitude (every numpy call on this path pays for caches a planner run left cold).
        extreme = max(float(arr.max(initial=0)), -float(arr.min(initial=0)))
        if not math.isfinite(extreme):
            raise InputError(name, "contains NaN or Inf")
        if max_abs is not None and extreme > max_abs:
            raise InputError(name, f"values beyond +-{max_abs:g}")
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


def decode(
    req: PlanOptions, arrays: dict[str, np.ndarray], info: ModelInfo, settings: Settings, arrival: float
) -> PlanJob:
    """A validated request (ScenePlanRequest or ImagePlanRequest from JSON, BinaryPlanFields +
    its tensors from safetensors) -> a PlanJob. Fields a form does not have read as None."""
    start = time.perf_counter()
    if req.top_k > settings.max_top_k:
        raise InputError("top_k", f"must be between 1 and {settings.max_top_k}")
    threshold = (
        settings.confidence_threshold if req.confidence_threshold is None else req.confidence_threshold
    )
    if not settings.threshold_min <= threshold <= settings.threshold_max:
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
    if rule_filter and not has_images:
        raise InputError(
            "rule_filter",
            "needs images: it checks trajectories against the encoder's predicted agents and lanes",
        )
    ego = info.spec.ego_state(arrays.get("ego_state", req.ego_state))
    if np.abs(ego).max(initial=0) > MAX_INPUT_ABS:
        raise InputError("ego_state", f"values beyond +-{MAX_INPUT_ABS:g}")
    t = info.vocabulary.shape[1]
    cand_value = arrays.get("candidates", getattr(req, "candidates", None))
    if cand_value is None or (isinstance(cand_value, list) and not cand_value):
        candidates = np.zeros((0, t, 2), np.float32)  # [] is no candidates, not a 1-d array
    else:
        candidates = parse_array("candidates", cand_value, "float32", 3)
        if candidates.shape[1:] != (t, 2) or len(candidates) > settings.max_candidates:
            raise InputError(
                "candidates",
                f"expected shape (K, {t}, 2) with K <= {settings.max_candidates}, got {list(candidates.shape)}",
            )
        if np.abs(candidates).max(initial=0) > MAX_COORD_M:
            raise InputError("candidates", f"coordinates beyond +-{MAX_COORD_M} m")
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


# ---------------------------------------------------------------------------------------- encode


def confidence_of(probs: np.ndarray) -> Confidence:
    """probs: (N + K,) one distribution."""
    top2 = np.partition(probs, -2)[-2:] if len(probs) > 1 else np.array([0.0, probs[0]])
    # p log p -> 0 as p -> 0: a zero probability meets log(tiny) and adds 0. One pass, no mask:
    # the first numpy calls after a planner run are the slow ones (cold caches), so fewer pay.
    # The log in float64, so the sum accumulates in float64 (float32 put a uniform distribution's
    # normalised entropy above 1 at N = 16384).
    entropy = -float(probs @ np.log(np.maximum(probs, np.finfo(probs.dtype).tiny), dtype=np.float64))
    return Confidence(
        top1=float(top2[1]),
        margin=float(top2[1] - top2[0]),
        normalized_entropy=entropy / math.log(len(probs)) if len(probs) > 1 else 0.0,
    )


def encode(job: PlanJob, row: dict[str, np.ndarray], info: ModelInfo, started: float) -> PlanResponse:
    """One job's outputs -> its response. `started` is when its batch began (end of queueing).
    The response is built as plain data and validated into PlanResponse in one call: ~40 nested
    model constructions cost 3x as much, and this runs on the event loop once per plan."""
    t0 = time.perf_counter()
    vocab_probs, cand_probs = row["probabilities"], row["candidate_probabilities"]
    probs = np.concatenate([vocab_probs, cand_probs]) if len(cand_probs) else vocab_probs  # (N + K,)
    n = len(vocab_probs)
    ranked_probs, report = probs, None
    if job.rule_filter:
        everything = np.concatenate([info.vocabulary, job.candidates])  # (N + K, T, 2)
        conflict = perceived_conflicts(everything, row, reach=MAP_AHEAD)
        kept = int((~conflict).sum())
        report = {"dropped": int(conflict.sum()), "kept": kept, "all_conflicting": kept == 0}
        if kept:
            ranked_probs = np.where(conflict, -1.0, probs)  # conflicting entries rank below every real one
    k = min(job.top_k, report["kept"] if report is not None and report["kept"] else len(probs))
    top = np.argpartition(-ranked_probs, k - 1)[:k]
    top = top[np.argsort(-ranked_probs[top], kind="stable")]
    steps = info.steps
    ranked = []
    for rank, idx in enumerate(top.tolist(), 1):
        is_vocab = idx < n
        traj = info.vocabulary[idx] if is_vocab else job.candidates[idx - n]
        ranked.append(
            {
                "rank": rank,
                "source": "vocabulary" if is_vocab else "candidate",
                "index": idx if is_vocab else idx - n,
                "probability": float(probs[idx]),
                "waypoints": [
                    {"t": t, "x": x, "y": y} for t, (x, y) in zip(steps, traj.tolist(), strict=True)
                ],
            }
        )
    # Confidence is the model's, over the unfiltered distribution (the paper's switching signal).
    conf = confidence_of(probs)
    learned = conf.top1 >= job.threshold
    reason = f"top-1 probability {conf.top1:.4f} {'>=' if learned else '<'} threshold {job.threshold:.4f}"
    if report is not None and report["all_conflicting"]:
        learned, reason = False, "every trajectory conflicts with the predicted agents or lanes"
    encode_ms = (time.perf_counter() - t0) * 1000.0
    now = time.monotonic()
    return PlanResponse.model_validate(
        {
            "request_id": job.request_id,
            "trajectories": ranked,
            "confidence": conf,
            "decision": {
                "use": "learned" if learned else "fallback",
                "threshold": job.threshold,
                "reason": reason,
            },
            "model": {"name": info.name, "version": info.version, "checksum": info.checksum},
            "timings": {
                "queue_ms": max((started - job.arrival) * 1000.0 - job.decode_ms, 0.0),
                "decode_ms": job.decode_ms,
                "encoder_ms": job.timings.get("encoder_ms", 0.0),
                "planner_ms": job.timings.get("planner_ms", 0.0),
                "encode_ms": encode_ms,
                "total_ms": (now - job.arrival) * 1000.0,
                "batch_size": int(job.timings.get("batch_size", 1)),
            },
            "distribution": vocab_probs.tolist() if job.return_distribution else None,
            "rule_filter": report,
        }
    )
