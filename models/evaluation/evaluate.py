"""`vadv2-eval open-loop`: the paper's open-loop metrics on the test seeds (`vadv2-eval
closed-loop`, driving with the planner in the loop, lives in the closed_loop package, and
`vadv2-eval calibrate` in calibrate.py).

    vadv2-eval open-loop runs/vadv2/best.pt --baseline runs/det/best.pt --out report.json

For each checkpoint: L2 and collision rate at 1 s / 2 s / 3 s of the top-1 plan, and, for the
probabilistic planner, the calibration of its top-1 probability: the event is "the top-1 entry is
the demonstration's best-matching vocabulary entry", which is exactly what p(a) is trained to
predict. A picture shows one scene with the top-K trajectories coloured by probability.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np
import torch

from vadv2.contract.arguments import (
    integer_at_least,
    non_negative_number,
    positive_number,
    probabilities,
    probability,
    refine_tolerance,
)
from vadv2.contract.config import VADv2Config
from vadv2.contract.features import FeatureSpec
from vadv2.models.checkpoint import CheckpointError, load_checkpoint
from vadv2.models.data.dataset import DemoSplit, load_split
from vadv2.models.metrics import calibration, collision_at, l2_at
from vadv2.models.model import VADv2
from vadv2.models.vocabulary import best_match

from .calibrate import OBJECTIVE_TEXT, calibrate
from .closed_loop import cli as closed_loop
from .closed_loop.episode import PLAN_RATES, POLICIES, SEED_BASE

log = logging.getLogger("vadv2.eval")


@torch.no_grad()
def predict(model: VADv2, split: DemoSplit, batch_size: int = 64, top_k: int = 5) -> dict[str, np.ndarray]:
    """Top-K plans (S, K, T, 2), their probabilities (S, K) and indices (S, K) over a split."""
    config = model.config
    spec = FeatureSpec.from_config(config)
    trajs, probs, idxs = [], [], []
    for start in range(0, len(split), batch_size):
        index = np.arange(start, min(start + batch_size, len(split)))
        a = split.arrays
        f = spec.build_batch(
            split.images(index, config.image_history), a["navi"][index], a["ego_state"][index]
        )
        out, _ = model(
            torch.from_numpy(f["images"]), torch.from_numpy(f["navi"]), torch.from_numpy(f["ego_state"])
        )
        if out.logits is None:
            trajs.append(out.trajectory[:, None].numpy())
            probs.append(np.ones((len(index), 1), np.float32))
            idxs.append(np.full((len(index), 1), -1))
        else:
            p, i = out.logits.softmax(-1).topk(top_k, dim=-1)
            trajs.append(model.vocabulary[i].numpy())
            probs.append(p.numpy())
            idxs.append(i.numpy())
    return {
        "trajectories": np.concatenate(trajs),
        "probabilities": np.concatenate(probs),
        "indices": np.concatenate(idxs),
    }


def evaluate(model: VADv2, split: DemoSplit) -> tuple[dict, dict[str, np.ndarray]]:
    config: VADv2Config = model.config
    pred = predict(model, split)
    top1 = pred["trajectories"][:, 0]
    report = {"planner": config.planner, "samples": len(split)}
    report.update(l2_at(top1, split.arrays["trajectory"], config.dt))
    report.update(collision_at(top1, split.arrays, config.dt))
    if config.planner == "probabilistic":
        target = best_match(split.arrays["trajectory"], model.vocabulary.numpy())
        report["calibration"] = calibration(pred["probabilities"][:, 0], pred["indices"][:, 0] == target)
        report["oracle"] = l2_at(model.vocabulary.numpy()[target], split.arrays["trajectory"], config.dt)
        report["threshold_study"] = threshold_study(
            pred["probabilities"][:, 0], top1, split.arrays["trajectory"]
        )
    return report, pred


def threshold_study(confidence: np.ndarray, top1: np.ndarray, gt: np.ndarray) -> list[dict]:
    """Open-loop view of confidence switching: for thresholds at confidence quantiles, the share of
    samples that would fall back and the 3 s error of the plans kept vs those handed over. (The
    closed-loop study decides the service default; this shows whether the signal separates.)"""
    err = np.linalg.norm(top1[:, -1] - gt[:, -1], axis=-1)  # (S,) endpoint error, m
    rows = []
    for q in (0.0, 0.05, 0.1, 0.2, 0.3, 0.5):
        thr = float(np.quantile(confidence, q)) if q > 0 else 0.0
        low = confidence < thr
        rows.append(
            {
                "threshold": thr,
                "fallback_rate": float(low.mean()),
                "kept_endpoint_error_m": float(err[~low].mean()) if (~low).any() else None,
                "fallback_endpoint_error_m": float(err[low].mean()) if low.any() else None,
            }
        )
    return rows


def draw_scene(
    path: Path, split: DemoSplit, i: int, pred: dict[str, np.ndarray], config: VADv2Config, title: str
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frame = split.images(np.array([i]), config.image_history)[0, -1]
    w, h, s = config.image_width, config.image_height, config.image_scale
    extent = (-0.25 * w / s, 0.75 * w / s, -0.5 * h / s, 0.5 * h / s)  # ego at 25 % of the width, mid-height
    fig, ax = plt.subplots(figsize=(9, 3.4), dpi=110)
    ax.imshow(frame, cmap="gray", extent=extent, vmin=0, vmax=255)
    probs = pred["probabilities"][i]
    cmap = plt.get_cmap("plasma")
    for k in np.argsort(probs):  # most probable drawn last, on top
        traj = np.concatenate([[[0.0, 0.0]], pred["trajectories"][i, k]])
        c = cmap(probs[k] / max(probs.max(), 1e-9))
        ax.plot(traj[:, 0], traj[:, 1], "-o", color=c, lw=2, ms=3, label=f"p={probs[k]:.2f}")
    gt = np.concatenate([[[0.0, 0.0]], split.arrays["trajectory"][i]])
    ax.plot(gt[:, 0], gt[:, 1], "--", color="lime", lw=1.5, label="expert")
    ax.set(xlim=extent[:2], ylim=extent[2:], xlabel="x forward (m)", ylabel="y left (m)", title=title)
    ax.legend(loc="upper right", fontsize=7, ncol=3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def open_loop(args) -> int:
    try:
        split = load_split(args.data, args.split)
        paths = {"vadv2": args.checkpoint, "deterministic": args.baseline}
        models = {"vadv2": load_checkpoint(args.checkpoint)[0]}
        if args.baseline:
            models["deterministic"] = load_checkpoint(args.baseline, planner="deterministic")[0]
        for name, model in models.items():
            split.check_sensor(model.config.image_height, model.config.image_width, paths[name])
    except (CheckpointError, FileNotFoundError, ValueError) as exc:
        print(f"vadv2-eval: error: {exc}", file=sys.stderr)  # noqa: T201
        return 2
    if args.max_samples:
        split = split.subset(np.arange(min(args.max_samples, len(split))))
    report = {
        "split": args.split,
        "data": str(args.data),
        "checkpoints": {"vadv2": str(args.checkpoint), "deterministic": args.baseline},
    }
    preds = {}
    for name, model in models.items():
        log.info("evaluating %s on %d %s samples", name, len(split), args.split)
        report[name], preds[name] = evaluate(model, split)
    if "deterministic" in report:
        p, d = report["vadv2"], report["deterministic"]
        report["targets"] = {
            "collision_3s_not_above_deterministic": p["collision_3s"] <= d["collision_3s"],
            "l2_3s_within_1.1x_deterministic": p["l2_3s"] <= 1.1 * d["l2_3s"],
            "ece_at_most_0.05": p.get("calibration", {}).get("ece", 1.0) <= 0.05,
        }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    if args.picture:
        # The scene where the planner is least sure: where a distribution says most.
        i = int(np.argmin(preds["vadv2"]["probabilities"][:, 0]))
        draw_scene(
            Path(args.picture),
            split,
            i,
            preds["vadv2"],
            models["vadv2"].config,
            f"VADv2 top-5, {args.split} sample {i}",
        )
    log.info(
        "wrote %s: %s",
        out,
        json.dumps({k: v for k, v in report["vadv2"].items() if k.startswith(("l2", "coll"))}),
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="vadv2-eval", description="Evaluate VADv2 checkpoints.")
    sub = parser.add_subparsers(dest="command", required=True)
    ol = sub.add_parser("open-loop", help="L2 / collision at 1-3 s and top-1 calibration on the test seeds")
    ol.add_argument("checkpoint", help="the VADv2 checkpoint (.pt)")
    ol.add_argument("--baseline", help="a deterministic-planner checkpoint to report beside it")
    ol.add_argument("--data", default="data/demos", help="vadv2-data folder (default data/demos)")
    ol.add_argument(
        "--split", default="test", choices=["train", "val", "test"], help="split to evaluate (default test)"
    )
    ol.add_argument(
        "--max-samples",
        type=integer_at_least(0),
        default=0,
        help="evaluate only the first N samples (0: all)",
    )
    ol.add_argument("--out", default="runs/report.json", help="JSON report path (default runs/report.json)")
    ol.add_argument("--picture", help="PNG of one scene with the top-K trajectories coloured by probability")
    cal = sub.add_parser(
        "calibrate", help="fit the planning distribution's temperature on val; ECE on test before and after"
    )
    cal.add_argument("checkpoint", help="the VADv2 checkpoint (.pt)")
    cal.add_argument(
        "--data", default="data/demos", help="vadv2-data folder with val and test splits (default data/demos)"
    )
    cal.add_argument(
        "--out", required=True, help="calibrated checkpoint to write (the temperature folded in)"
    )
    cal.add_argument(
        "--report", default="runs/calibration.json", help="JSON report (default runs/calibration.json)"
    )
    cal.add_argument("--picture", help="reliability diagram PNG, before and after")
    cal.add_argument(
        "--objective",
        default="nll",
        choices=sorted(OBJECTIVE_TEXT),
        help="what the temperature minimises on val: nll (of the best-matching entry, default) or "
        "top1_ece (the switching signal's calibration error)",
    )
    from vadv2.models.data.highway import SCENES

    cl = sub.add_parser(
        "closed-loop",
        help="drive highway-env with the planner in the loop (see models/evaluation/closed_loop/)",
    )
    src = cl.add_mutually_exclusive_group()
    src.add_argument("--url", help="a running vadv2-serve, called through the SDK")
    src.add_argument("--model-dir", help="an exported model run in-process (default: the shipped one)")
    cl.add_argument("--baseline", help="deterministic-planner checkpoint for the 'deterministic' policy")
    cl.add_argument(
        "--policies", default=",".join(POLICIES), help=f"comma-separated, from {','.join(POLICIES)}"
    )
    cl.add_argument(
        "--episodes", type=integer_at_least(1), default=50, help="episodes per policy (default 50)"
    )
    cl.add_argument(
        "--split", default="test", choices=sorted(SEED_BASE), help="closed-loop seed range (default test)"
    )
    cl.add_argument("--seed", type=integer_at_least(0), help="first seed, overriding the split's range")
    cl.add_argument(
        "--env",
        default=",".join(SCENES),
        help="comma-separated scene families or highway-env ids, in rotation",
    )
    cl.add_argument("--env-config", help="JSON object of highway-env configuration overrides")
    cl.add_argument(
        "--duration", type=positive_number, default=30.0, help="episode length in seconds (default 30)"
    )
    cl.add_argument(
        "--plan-hz",
        type=int,
        choices=PLAN_RATES,
        default=PLAN_RATES[0],
        help="how often every policy re-plans: 2 (the data's rate, one plan per waypoint) or 10 (every "
        "simulation step, as a planner on a car runs); the sensor's frames stay 0.5 s apart (default 2)",
    )
    cl.add_argument(
        "--consistency",
        type=non_negative_number,
        default=0.0,
        help="the VADv2 policies send the plan they are following and this consistency_weight (per metre): the "
        "service prefers trajectories close to it (default 0: every plan chosen afresh)",
    )
    cl.add_argument(
        "--refine",
        type=refine_tolerance,
        default=None,
        help="the learned policies (VADv2 and the deterministic baseline) refine their top-1 with the "
        "service's post-solver at this refine_tolerance (m) and drive it: the least-jerk plan from the ego's "
        "speed and acceleration near the chosen trajectory; 0: drive it as it is (default: the served "
        "model's post_solver)",
    )
    cl.add_argument(
        "--threshold",
        type=probability,
        help="confidence threshold of vadv2-switch (default: the served model's rule)",
    )
    cl.add_argument(
        "--conflict-threshold",
        type=probability,
        help="vadv2-switch also falls back where the conflict mass exceeds this (default: the served model's rule)",
    )
    cl.add_argument(
        "--thresholds",
        type=probabilities,
        help="comma-separated thresholds for the switching study (vadv2-switch at each)",
    )
    cl.add_argument("--workers", type=integer_at_least(1), default=2, help="episode processes (default 2)")
    cl.add_argument(
        "--threads", type=integer_at_least(1), default=1, help="inference threads per process (default 1)"
    )
    cl.add_argument(
        "--out",
        default="runs/closed-loop.json",
        help="results JSON; .md and .png are written beside it (default runs/closed-loop.json)",
    )
    cl.add_argument("--gif", help="also write an animated GIF of one episode with the top-K drawn")
    cl.add_argument("--gif-policy", default="vadv2-switch", choices=POLICIES, help="policy shown in the GIF")
    cl.add_argument(
        "--gif-episode", type=integer_at_least(0), default=0, help="which of the seeds the GIF shows"
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    if args.command == "closed-loop":
        return closed_loop.run(args)
    if args.command == "calibrate":
        return calibrate(args)
    torch.set_num_threads(max(torch.get_num_threads(), 1))
    return open_loop(args)


if __name__ == "__main__":
    raise SystemExit(main())
