"""The planners a closed-loop episode can call; each answers a `Proposal` per planning step."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from vadv2_client import Plan

TOP_K = 5


@dataclass
class Proposal:
    """One planning step's answer. trajectories (K, T, 2): ego frame at planning time, ranked."""

    trajectories: np.ndarray
    probabilities: np.ndarray
    confidence: float  # top-1 probability of the full distribution (1 for the deterministic planner)
    fallback: bool  # hand this step to the rule-based planner
    latency_ms: float


def proposal_from_plan(plan: Plan, latency_ms: float) -> Proposal:
    """The SDK's `Plan` (the one parser of a /plan answer) -> Proposal; the service and the
    in-process path share it."""
    return Proposal(
        plan.trajectories, plan.probabilities, plan.confidence.top1, not plan.use_learned, latency_ms
    )


class ServicePlanner:
    """The planner behind a running vadv2-serve, called through the SDK."""

    def __init__(self, url: str):
        from vadv2_client import PlannerClient

        self.client = PlannerClient(url, timeout=30.0)

    def plan(self, images, ego_state, navi, threshold: float, rule_filter: bool) -> Proposal:
        start = time.perf_counter()
        plan = self.client.plan_images(
            images,
            [float(v) for v in ego_state],
            navi,
            top_k=TOP_K,
            confidence_threshold=threshold,
            rule_filter=rule_filter,
        )
        return proposal_from_plan(plan, (time.perf_counter() - start) * 1000.0)


class ModelDirPlanner:
    """An exported model run in-process by the service's own engine and pipeline (no HTTP)."""

    def __init__(self, model_dir: Path, threads: int):
        from vadv2.service.engine import Engine
        from vadv2.service.settings import Settings

        self.settings = Settings(model_dir=model_dir, threads=threads)
        self.engine = Engine(Path(model_dir), threads)
        self.engine.warm_up(1)

    def plan(self, images, ego_state, navi, threshold: float, rule_filter: bool) -> Proposal:
        from vadv2.service.pipeline import decode, encode, run_batch
        from vadv2.service.protocol import PlanRequest

        start = time.perf_counter()
        req = PlanRequest(
            navi=navi,
            ego_state=[float(v) for v in ego_state],
            top_k=TOP_K,
            confidence_threshold=threshold,
            rule_filter=rule_filter,
        )
        job = decode(req, {"images": images}, self.engine.info, self.settings, time.monotonic())
        row = run_batch(self.engine, [job])[0]
        plan = Plan.from_response(encode(job, row, self.engine.info, time.monotonic()).model_dump())
        return proposal_from_plan(plan, (time.perf_counter() - start) * 1000.0)


class CheckpointPlanner:
    """A PyTorch checkpoint (the deterministic baseline is evaluated this way: it is not exported)."""

    def __init__(self, checkpoint: Path, threads: int):
        import torch

        from vadv2.contract.features import FeatureSpec
        from vadv2.models.checkpoint import load_checkpoint

        torch.set_num_threads(max(threads, 1))
        self.model = load_checkpoint(checkpoint)[0].float().eval()
        self.spec = FeatureSpec.from_config(self.model.config)

    def plan(self, images, ego_state, navi, threshold: float, rule_filter: bool) -> Proposal:
        import torch

        if rule_filter:
            raise ValueError("the rule filter runs in the service: use --model-dir or --url for vadv2-filter")
        start = time.perf_counter()
        f = self.spec.build_batch(images[None], np.array([navi]), np.asarray(ego_state, np.float32)[None])
        trajs, probs = self.model.plan(
            *(torch.from_numpy(f[k]) for k in ("images", "navi", "ego_state")), top_k=TOP_K
        )
        p = probs[0].numpy()
        return Proposal(
            trajs[0].numpy(), p, float(p[0]), float(p[0]) < threshold, (time.perf_counter() - start) * 1000.0
        )
