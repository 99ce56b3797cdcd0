"""`vadv2-eval calibrate`: the planning distribution's temperature, fitted on val and folded into
the checkpoint's score head, with the test split's top-1 ECE before and after and a reliability
diagram."""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import numpy as np
import torch

from vadv2.contract.features import FeatureSpec
from vadv2.models.checkpoint import CheckpointError, load_checkpoint
from vadv2.models.data.dataset import DemoSplit, load_split
from vadv2.models.model import VADv2
from vadv2.models.vocabulary import best_match

log = logging.getLogger("vadv2.eval")


@torch.no_grad()
def all_logits(model: VADv2, split: DemoSplit, batch_size: int = 64) -> torch.Tensor:
    """(S, N) logits over the whole vocabulary for every sample of a split."""
    config = model.config
    spec = FeatureSpec.from_config(config)
    out = []
    for start in range(0, len(split), batch_size):
        index = np.arange(start, min(start + batch_size, len(split)))
        a = split.arrays
        f = spec.build_batch(
            split.images(index, config.image_history), a["navi"][index], a["ego_state"][index]
        )
        out.append(model(*(torch.from_numpy(f[k]) for k in ("images", "navi", "ego_state")))[0].logits)
    return torch.cat(out)


OBJECTIVE_TEXT = {"nll": "NLL of the best-matching entry", "top1_ece": "top-1 ECE (10 bins)"}


def calibrate(args) -> int:
    """Fit the temperature on val, report top-1 ECE on test before and after, write the calibrated
    checkpoint (temperature folded in) and a reliability diagram."""
    from vadv2.models.calibration import fit_temperature, fold_temperature, nll, top1_calibration, top1_ece
    from vadv2.models.checkpoint import save_checkpoint

    try:
        model, provenance = load_checkpoint(args.checkpoint)
        val, test = load_split(args.data, "val"), load_split(args.data, "test")
        val.check_sensor(model.config.image_height, model.config.image_width, args.checkpoint)
    except (CheckpointError, FileNotFoundError, ValueError) as exc:
        print(f"vadv2-eval: error: {exc}", file=sys.stderr)  # noqa: T201
        return 2
    if model.config.planner != "probabilistic":
        msg = "only the probabilistic planner has a distribution to calibrate"
        print(f"vadv2-eval: error: {msg}", file=sys.stderr)  # noqa: T201
        return 2
    vocab = model.vocabulary.numpy()
    val_logits = all_logits(model, val)
    val_target = torch.from_numpy(best_match(val.arrays["trajectory"], vocab))
    temperature = fit_temperature(val_logits, val_target, args.objective)
    test_logits = all_logits(model, test)
    test_target = torch.from_numpy(best_match(test.arrays["trajectory"], vocab))
    before = top1_calibration(test_logits, test_target, 1.0)
    after = top1_calibration(test_logits, test_target, temperature)
    report = {
        "temperature": temperature,
        "objective": args.objective,
        "fitted_on": f"{args.data} val ({len(val)} samples), {OBJECTIVE_TEXT[args.objective]}",
        "val_nll": {
            "before": nll(val_logits, val_target, 1.0),
            "after": nll(val_logits, val_target, temperature),
        },
        "val_top1_ece": {
            "before": top1_ece(val_logits, val_target, 1.0),
            "after": top1_ece(val_logits, val_target, temperature),
        },
        "test_samples": len(test),
        "test_top1_ece": {"before": before["ece"], "after": after["ece"]},
        "test_top1_accuracy": before["accuracy"],  # the top-1 is the same at any T
        "reliability": {"before": before["bins"], "after": after["bins"]},
    }
    fold_temperature(model, temperature)
    save_checkpoint(
        args.out,
        model,
        {
            **provenance,
            "calibration": {
                k: report[k] for k in ("temperature", "objective", "fitted_on", "val_nll", "test_top1_ece")
            },
        },
    )
    report_path = Path(args.report)
    report_path.parent.mkdir(parents=True, exist_ok=True)
    report_path.write_text(json.dumps(report, indent=2) + "\n")
    if args.picture:
        reliability_diagram(Path(args.picture), before, after, temperature)
    log.info(
        "temperature %.3f: test top-1 ECE %.3f -> %.3f; wrote %s and %s",
        temperature,
        before["ece"],
        after["ece"],
        args.out,
        report_path,
    )
    return 0


def reliability_diagram(path: Path, before: dict, after: dict, temperature: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.6, 4.2), dpi=110)
    ax.plot([0, 1], [0, 1], ":", color="gray", label="perfect calibration")
    for name, cal, style in (("before", before, "o--"), (f"after (T = {temperature:.2f})", after, "s-")):
        conf = [b["confidence"] for b in cal["bins"]]
        acc = [b["accuracy"] for b in cal["bins"]]
        ax.plot(conf, acc, style, label=f"{name}: ECE {cal['ece']:.3f}")
    ax.set(
        xlabel="top-1 probability",
        ylabel="top-1 accuracy (best-matching entry)",
        xlim=(0, 1),
        ylim=(0, 1),
        title="VADv2 top-1 reliability, test split",
    )
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
