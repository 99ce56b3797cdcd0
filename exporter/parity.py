"""onnxruntime vs PyTorch on the same inputs: the export is only trusted where they agree."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from vadv2.models.features import FeatureSpec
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


def _session(path: Path):
    import onnxruntime as ort

    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def encoder_parity(model: VADv2, path: Path, images: np.ndarray) -> dict:
    sess = _session(path)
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
    return {"samples": len(images), "max_abs_diff": diffs}


def planner_parity(
    model: VADv2,
    path: Path,
    images: np.ndarray,
    navi: np.ndarray,
    ego: np.ndarray,
    candidates: np.ndarray,
    require_top1: bool,
) -> dict:
    """Scores the vocabulary with PyTorch and with the graph at `path` from the same (PyTorch)
    scene tokens: max abs logit difference, top-1 agreement, top-10 overlap."""
    sess = _session(path)
    with torch.no_grad():
        scene, _ = model.scene_encoder(torch.from_numpy(images))
        nv, eg = torch.from_numpy(navi), torch.from_numpy(ego)
        ref = model.planner(scene, nv, eg).logits.numpy()
        planner = model.planner
        ref_cand = planner.score_tokens(
            planner.planning_token(torch.from_numpy(candidates)), scene, nv, eg
        ).numpy()
    feeds = {"navi": navi, "ego_state": ego, "candidates": candidates}
    for g in model.config.active_groups:
        feeds[f"{g.name}_tokens"] = scene.tokens[g.name].numpy()
        feeds[f"{g.name}_mask"] = scene.masks[g.name].numpy()
    logits, _, cand_logits, _ = sess.run(None, feeds)
    top1 = float((logits.argmax(-1) == ref.argmax(-1)).mean())
    k = min(10, logits.shape[1])
    top_ort, top_ref = np.argsort(-logits, axis=1)[:, :k], np.argsort(-ref, axis=1)[:, :k]
    overlap = np.array([len(set(a) & set(b)) for a, b in zip(top_ort, top_ref, strict=True)])
    result = {
        "samples": len(images),
        "max_abs_logit_diff": float(np.abs(logits - ref).max()),
        "candidate_max_abs_logit_diff": float(np.abs(cand_logits - ref_cand).max()),
        "top1_agreement": top1,
        "top10_overlap_mean": float(overlap.mean()),
        "top10_overlap_min": int(overlap.min()),
    }
    if require_top1 and top1 < 1.0:
        raise ParityError(f"{path.name}: top-1 agrees with PyTorch on only {top1:.1%} of {len(images)} samples "
                          f"(max abs logit diff {result['max_abs_logit_diff']:.2e}); refusing to write a model that plans differently")  # fmt: skip
    return result
