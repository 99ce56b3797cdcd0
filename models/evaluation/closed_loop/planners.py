"""The planners a closed-loop episode can call. Every one answers with the SDK's `Plan`, the one
type of a ranked answer that the service's clients consume, so the episode reads one kind."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from vadv2_client import Confidence, Plan

from vadv2.contract.post_solver import refine_from_state

TOP_K = 5


def local_plan(
    trajectories: np.ndarray,
    probabilities: np.ndarray,
    source: str,
    dt: float,
    refined: np.ndarray | None = None,
) -> Plan:
    """A `Plan` made in this process without the service (the oracle, DART, the deterministic
    checkpoint): trajectories (K, T, 2) ranked, probabilities (K,), the refined top-1 (T, 2) where
    the post-solver ran. It always drives (these sources have no switching), and its confidence is
    its top-1 probability."""
    p = np.asarray(probabilities, np.float32)
    margin = float(p[0] - p[1]) if len(p) > 1 else float(p[0])
    return Plan(
        request_id="",
        trajectories=np.asarray(trajectories, np.float32),
        times=(np.arange(trajectories.shape[1], dtype=np.float32) + 1) * dt,
        probabilities=p,
        sources=[source] * len(p),
        indices=np.full(len(p), -1),
        confidence=Confidence(top1=float(p[0]), margin=margin, normalized_entropy=0.0),
        decision="learned",
        threshold=0.0,
        reason=source,
        model={"name": source},
        timings={},
        refined=refined,
    )


class ServicePlanner:
    """The planner behind a running vadv2-serve, called through the SDK."""

    def __init__(self, url: str):
        from vadv2_client import PlannerClient

        self.client = PlannerClient(url, timeout=30.0)

    def plan(self, images, ego_state, navi, threshold: float, rule_filter: bool, **options) -> Plan:
        """options: conflict_threshold, previous_plan, consistency_weight and refine_tolerance, as the
        SDK takes them."""
        return self.client.plan_images(
            images,
            [float(v) for v in ego_state],
            navi,
            top_k=TOP_K,
            confidence_threshold=threshold,
            rule_filter=rule_filter,
            **options,
        )


class ModelDirPlanner:
    """An exported model run in-process by the service's own engine and pipeline (no HTTP)."""

    def __init__(self, model_dir: Path, threads: int):
        from vadv2.service.engine import Engine
        from vadv2.service.settings import Settings

        self.settings = Settings(model_dir=model_dir, threads=threads)
        self.engine = Engine(Path(model_dir), threads)
        self.engine.warm_up(1)

    def plan(
        self,
        images,
        ego_state,
        navi,
        threshold: float,
        rule_filter: bool,
        conflict_threshold=None,
        previous_plan=None,
        consistency_weight=None,
        refine_tolerance=None,
    ) -> Plan:
        from vadv2.service.pipeline import decode, run_batch
        from vadv2.service.protocol import PlanRequest
        from vadv2.service.response import encode

        req = PlanRequest(
            navi=navi,
            ego_state=[float(v) for v in ego_state],
            top_k=TOP_K,
            confidence_threshold=threshold,
            rule_filter=rule_filter,
            conflict_threshold=conflict_threshold,
            consistency_weight=consistency_weight,
            refine_tolerance=refine_tolerance,
        )
        arrays = {"images": images, **({"previous_plan": previous_plan} if previous_plan is not None else {})}
        job = decode(req, arrays, self.engine.info, self.settings, time.monotonic())
        row = run_batch(self.engine, [job])[0]
        return Plan.from_response(encode(job, row, self.engine.info, time.monotonic()).model_dump())


class CheckpointPlanner:
    """A PyTorch checkpoint (the deterministic baseline is evaluated this way: it is not exported)."""

    def __init__(self, checkpoint: Path, threads: int):
        import torch

        from vadv2.contract.features import FeatureSpec
        from vadv2.models.checkpoint import load_checkpoint

        torch.set_num_threads(max(threads, 1))
        self.model = load_checkpoint(checkpoint, planner="deterministic")[0].float().eval()
        self.spec = FeatureSpec.from_config(self.model.config)

    def plan(
        self, images, ego_state, navi, threshold: float, rule_filter: bool, refine_tolerance=None
    ) -> Plan:
        """refine_tolerance (m): refine the top-1 with the service's post-solver, as VADv2's is (0 or
        None: not)."""
        import torch

        if rule_filter:
            raise ValueError("the rule filter runs in the service: use --model-dir or --url for vadv2-filter")
        f = self.spec.build_batch(images[None], np.array([navi]), np.asarray(ego_state, np.float32)[None])
        trajs, probs = self.model.plan(
            *(torch.from_numpy(f[k]) for k in ("images", "navi", "ego_state")), top_k=TOP_K
        )
        trajs, dt = trajs[0].numpy(), self.model.config.dt
        refined = (
            None
            if not refine_tolerance
            else refine_from_state(trajs[0], dt, ego_state, self.spec.ego_state_fields, refine_tolerance)
        )
        return local_plan(trajs, probs[0].numpy(), "checkpoint", dt, refined)
