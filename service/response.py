"""The pipeline's last verb: one job's graph outputs -> its ranked PlanResponse (the confidence,
the learned/fallback decision, the rule filter and the consistency term applied to the ranking,
the post-solver on the top-1)."""

from __future__ import annotations

import math
import time

import numpy as np

from vadv2.contract.conflict import MAP_AHEAD, conflict_mass, perceived_conflicts
from vadv2.contract.consistency import consistent_ranking, plan_distance
from vadv2.contract.post_solver import refine_from_state

from .engine import ModelInfo
from .pipeline import PlanJob
from .protocol import Confidence, PlanResponse


def confidence_of(probs: np.ndarray, conflict: float | None = None) -> Confidence:
    """probs: (N + K,) one distribution; conflict: its conflict mass where perception exists."""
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
        conflict=conflict,
    )


def encode(job: PlanJob, row: dict[str, np.ndarray], info: ModelInfo, started: float) -> PlanResponse:
    """One job's outputs -> its response. `started` is when its batch began (end of queueing).
    The response is built as plain data and validated into PlanResponse in one call: ~40 nested
    model constructions cost 3x as much, and this runs on the event loop once per plan."""
    t0 = time.perf_counter()
    vocab_probs, cand_probs = row["probabilities"], row["candidate_probabilities"]
    probs = np.concatenate([vocab_probs, cand_probs]) if len(cand_probs) else vocab_probs  # (N + K,)
    n = len(vocab_probs)
    ranked_probs, driven, report = probs, probs, None
    consistent = job.previous_plan is not None and job.consistency_weight > 0
    perceived = "agent_logits" in row  # an image request: the encoder's predictions are in the row
    if consistent or job.rule_filter or perceived:
        everything = np.concatenate([info.vocabulary, job.candidates])  # (N + K, T, 2)
    if consistent:
        distance = plan_distance(everything, info.dt, job.previous_plan)  # (N + K,)
        ranked_probs = consistent_ranking(probs, distance, job.consistency_weight)
        if perceived:
            # The distribution the ranking follows, p * exp(-w d) normalised: the conflict mass is
            # about the plans the car is about to drive, which the weight pulls towards the last one.
            driven = np.exp(ranked_probs - ranked_probs.max())
            driven /= driven.sum()
    if job.rule_filter:
        conflict = perceived_conflicts(everything, row, reach=MAP_AHEAD)  # (N + K,)
        kept = int((~conflict).sum())
        report = {"dropped": int(conflict.sum()), "kept": kept, "all_conflicting": kept == 0}
        if kept:
            # Conflicting entries rank below every real one.
            ranked_probs = np.where(conflict, -np.inf, ranked_probs)
    conflict_signal = (
        conflict_mass(driven, everything, row, conflict if job.rule_filter else None) if perceived else None
    )
    k = min(job.top_k, report["kept"] if report is not None and report["kept"] else len(probs))
    top = np.argpartition(-ranked_probs, k - 1)[:k]
    top = top[np.argsort(-ranked_probs[top], kind="stable")]
    steps = info.steps
    ranked, chosen = [], []
    for rank, idx in enumerate(top.tolist(), 1):
        is_vocab = idx < n
        traj = info.vocabulary[idx] if is_vocab else job.candidates[idx - n]
        chosen.append(traj)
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
    refined = None
    if job.refine_tolerance > 0:
        path = refine_from_state(
            chosen[0], info.dt, job.ego_state, info.spec.ego_state_fields, job.refine_tolerance
        )
        refined = [{"t": t, "x": x, "y": y} for t, (x, y) in zip(steps, path.tolist(), strict=True)]
    # Top-1, margin and entropy are the model's, over the unfiltered distribution (the paper's
    # switching signal); the conflict mass is over the distribution the ranking follows.
    conf = confidence_of(probs, conflict_signal)
    learned = conf.top1 >= job.threshold
    reason = f"top-1 probability {conf.top1:.4f} {'>=' if learned else '<'} threshold {job.threshold:.4f}"
    if learned and conf.conflict is not None and conf.conflict > job.conflict_threshold:
        learned = False
        reason = f"conflict mass {conf.conflict:.4f} > conflict threshold {job.conflict_threshold:.4f}"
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
                "conflict_threshold": job.conflict_threshold,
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
            "refined": refined,
            "distribution": vocab_probs.tolist() if job.return_distribution else None,
            "rule_filter": report,
        }
    )
