"""Open-loop planning metrics (paper Sec. 4: L2 and collision at 1 s / 2 s / 3 s) and the
calibration of the top-1 probability the service switches on. numpy only."""

from __future__ import annotations

import numpy as np

from vadv2.contract.conflict import collides

HORIZONS_S = (1.0, 2.0, 3.0)


def l2_at(pred: np.ndarray, gt: np.ndarray, dt: float) -> dict[str, float]:
    """pred, gt (S, T, 2) -> mean L2 (m) at each horizon, averaged over the waypoints up to it
    (the ST-P3 / VAD convention the paper's tables follow)."""
    err = np.linalg.norm(pred - gt, axis=-1)  # (S, T)
    return {f"l2_{int(h)}s": float(err[:, : int(round(h / dt))].mean()) for h in HORIZONS_S}


def collision_at(pred: np.ndarray, arrays: dict[str, np.ndarray], dt: float) -> dict[str, float]:
    """Fraction of samples whose planned trajectory, up to each horizon, overlaps the ground-truth
    future box of another agent. `arrays` holds the demonstration's agent_* arrays (S, A, ...)."""
    out = {}
    for h in HORIZONS_S:
        steps = int(round(h / dt))
        hits = [
            collides(
                pred[i : i + 1, :steps],
                arrays["agent_boxes"][i][v],
                arrays["agent_future"][i][v][:, :steps],
                arrays["agent_future_valid"][i][v][:, :steps],
            )[0]
            for i, v in enumerate(arrays["agent_valid"])
        ]
        out[f"collision_{int(h)}s"] = float(np.mean(hits))
    return out


def calibration(confidence: np.ndarray, correct: np.ndarray, bins: int = 10) -> dict:
    """Reliability table and expected calibration error of a confidence score.

    confidence (S,) in [0, 1]; correct (S,) bool. ECE = sum over equal-width bins of
    (bin share) * |accuracy - mean confidence|."""
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.digitize(confidence, edges[1:-1]), 0, bins - 1)
    table, ece = [], 0.0
    for b in range(bins):
        sel = which == b
        if not sel.any():
            continue
        acc, conf = float(correct[sel].mean()), float(confidence[sel].mean())
        ece += sel.mean() * abs(acc - conf)
        table.append(
            {
                "bin": [float(edges[b]), float(edges[b + 1])],
                "count": int(sel.sum()),
                "accuracy": acc,
                "confidence": conf,
            }
        )
    return {
        "ece": float(ece),
        "bins": table,
        "mean_confidence": float(confidence.mean()),
        "accuracy": float(correct.mean()),
    }
