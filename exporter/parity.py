"""onnxruntime vs PyTorch on the same inputs: the export is only trusted where they agree."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from vadv2.contract.conflict import conflict_mass
from vadv2.contract.features import FeatureSpec
from vadv2.contract.manifest import DEFAULT_CONFIDENCE_THRESHOLD, NEAR_TIE, EncoderParity, PlannerParity
from vadv2.contract.sessions import ort_session
from vadv2.models.model import VADv2


class ParityError(ValueError):
    """The exported graph disagrees with PyTorch beyond tolerance."""


def parity_inputs(model: VADv2, data: Path | None, samples: int) -> tuple[np.ndarray, ...]:
    """images (S, history, H, W) uint8, navi (S, C), ego (S, E) and 2 candidates (S, 2, T, 2) per
    sample: validation samples when a data folder is given, else seeded random scenes."""
    config = model.config
    spec = FeatureSpec.from_config(config)
    rng = np.random.default_rng(0)
    if data is not None:
        from vadv2.models.data.dataset import load_split

        split = load_split(data, "val")
        index = np.linspace(0, len(split) - 1, min(samples, len(split))).astype(int)
        a = split.arrays
        f = spec.build_batch(
            split.images(index, config.image_history), a["navi"][index], a["ego_state"][index]
        )
    else:
        s = samples
        f = spec.build_batch(
            rng.integers(0, 256, (s, *spec.image_shape), dtype=np.uint8),
            rng.integers(0, len(config.navi_classes), s),
            np.column_stack([rng.uniform(0, 35, s), rng.normal(0, 1, (s, len(config.ego_state_fields) - 1))]),
        )
    vocab = model.vocabulary.numpy()
    candidates = vocab[rng.integers(0, len(vocab), (len(f["images"]), 2))] + rng.normal(
        0, 0.5, (len(f["images"]), 2, config.num_waypoints, 2)
    )
    return f["images"], f["navi"], f["ego_state"], candidates.astype(np.float32)


def encoder_parity(model: VADv2, path: Path, images: np.ndarray) -> EncoderParity:
    sess = ort_session(path)
    names = [o.name for o in sess.get_outputs()]
    with torch.no_grad():
        scene, pred = model.scene_encoder(torch.from_numpy(images))
    ort_out = dict(zip(names, sess.run(None, {"images": images}), strict=True))
    diffs = {}
    for g in model.config.active_groups:
        diffs[f"{g.name}_tokens"] = float(
            np.abs(ort_out[f"{g.name}_tokens"] - scene.tokens[g.name].numpy()).max()
        )
    for k, v in pred.items():
        diffs[k] = float(np.abs(ort_out[k] - v.numpy()).max())
    return EncoderParity(samples=len(images), max_abs_diff=diffs)


def _softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def planner_parity(
    model: VADv2,
    planner,
    name: str,
    images: np.ndarray,
    navi: np.ndarray,
    ego: np.ndarray,
    candidates: np.ndarray,
    require_top1: bool,
    threshold: float = DEFAULT_CONFIDENCE_THRESHOLD,
    conflict_threshold: float = 1.0,
) -> PlannerParity:
    """Scores the vocabulary and the candidates with PyTorch and with `planner` (an onnxruntime
    session of a planner graph; `name` names it in errors) from the same (PyTorch) scene tokens:
    logit differences, plain and near-tie-aware top-1 agreement, top-10 overlap, the top-1
    probability's change and the switching decisions it flips at `threshold`, and the conflict
    mass's change and the decisions it flips at `conflict_threshold`. Probabilities are over all
    N + K entries, as the service ranks them."""
    with torch.no_grad():
        scene, pred = model.scene_encoder(torch.from_numpy(images))
        nv, eg = torch.from_numpy(navi), torch.from_numpy(ego)
        ref = model.planner(scene, nv, eg).logits.numpy()
        head = model.planner
        ref_cand = head.score_tokens(head.planning_token(torch.from_numpy(candidates)), scene, nv, eg).numpy()
    feeds = {"navi": navi, "ego_state": ego, "candidates": candidates}
    for g in model.config.active_groups:
        feeds[f"{g.name}_tokens"] = scene.tokens[g.name].numpy()
        feeds[f"{g.name}_mask"] = scene.masks[g.name].numpy()
    # One scene at a time, as the service runs a request at max_batch_size 1: a dynamically
    # quantised graph scales activations per batch tensor, so a batched run would measure another thing.
    runs = [planner.run(None, {k: v[i : i + 1] for k, v in feeds.items()}) for i in range(len(images))]
    logits, cand_logits = (np.concatenate([r[j] for r in runs]) for j in (0, 2))
    p_ref = _softmax(np.concatenate([ref, ref_cand], axis=1).astype(np.float64))  # (S, N + K)
    p_var = _softmax(np.concatenate([logits, cand_logits], axis=1).astype(np.float64))
    rows = np.arange(len(images))
    choice = p_var.argmax(-1)
    top1_ref, top1_var = p_ref.max(-1), p_var.max(-1)
    delta = np.abs(top1_var - top1_ref)
    k = min(10, logits.shape[1])
    top_ort, top_ref = np.argsort(-logits, axis=1)[:, :k], np.argsort(-ref, axis=1)[:, :k]
    overlap = np.array([len(set(a) & set(b)) for a, b in zip(top_ort, top_ref, strict=True)])
    vocab = model.vocabulary.numpy()
    mass_ref, mass_var = np.zeros((2, len(images)))
    for i in rows:
        everything = np.concatenate([vocab, candidates[i]])  # (N + K, T, 2)
        perception = {k: v[i].numpy() for k, v in pred.items()}
        mass_ref[i] = conflict_mass(p_ref[i], everything, perception)
        mass_var[i] = conflict_mass(p_var[i], everything, perception)
    result = PlannerParity(
        samples=len(images),
        max_abs_logit_diff=float(np.abs(logits - ref).max()),
        candidate_max_abs_logit_diff=float(np.abs(cand_logits - ref_cand).max()),
        top1_agreement=float((choice == p_ref.argmax(-1)).mean()),
        near_tie_agreement=float((p_ref[rows, choice] >= NEAR_TIE * top1_ref).mean()),
        top10_overlap_mean=float(overlap.mean()),
        top10_overlap_min=int(overlap.min()),
        delta_top1_probability_p50=float(np.percentile(delta, 50)),
        delta_top1_probability_p99=float(np.percentile(delta, 99)),
        decision_flips=float(((top1_ref < threshold) != (top1_var < threshold)).mean()),
        threshold=threshold,
        conflict_decision_flips=float(
            ((mass_ref > conflict_threshold) != (mass_var > conflict_threshold)).mean()
        ),
        delta_conflict_mass_p99=float(np.percentile(np.abs(mass_var - mass_ref), 99)),
        conflict_threshold=conflict_threshold,
    )
    if require_top1 and result.top1_agreement < 1.0:
        raise ParityError(
            f"{name}: top-1 agrees with PyTorch on only {result.top1_agreement:.1%} of {len(images)} samples "
            f"(max abs logit diff {result.max_abs_logit_diff:.2e}); refusing to write a model that plans differently"
        )
    return result
