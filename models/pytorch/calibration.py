"""Temperature scaling of the planning distribution (Guo et al., 2017), fitted on validation.

The top-1 probability is the confidence that switches between the learned and the rule-based
planner, so it must mean what it says. One scalar T divides every logit (the ranking is
unchanged); it is chosen on the validation split, by default by the negative log-likelihood of
the best-matching vocabulary entry (the event the distribution loss trains p(a) to predict), and
folded into the score head's last layer so the checkpoint, its export and the service all carry
it with no extra operation.

NLL weighs the whole distribution, the switching signal only the top-1 probability: the best
match is one of many near-equivalent entries, so NLL wants a flatter distribution than top-1
accuracy does (measured on the round-3 model: NLL's T = 0.905 left test top-1 ECE at 0.104).
`objective="top1_ece"` fits the T that makes the top-1 probability mean what it says instead
(T = 0.704 there: test top-1 ECE 0.036, at a val NLL 3.4 % above NLL's own fit); the shipped
model carries that one, because the top-1 probability is what the service switches on. A new
temperature moves every confidence, so the switching threshold is studied again on val after it.
"""

from __future__ import annotations

import numpy as np
import torch

from .metrics import calibration
from .model import VADv2


def nll(logits: torch.Tensor, target: torch.Tensor, temperature: float) -> float:
    """Mean -log p(target) of softmax(logits / T). logits (S, N), target (S,)."""
    scaled = logits / temperature
    return float((torch.logsumexp(scaled, -1) - scaled.gather(1, target[:, None]).squeeze(1)).mean())


def top1_calibration(logits: torch.Tensor, target: torch.Tensor, temperature: float) -> dict:
    """Reliability table and ECE of the top-1 probability of softmax(logits / T) against "the
    top-1 is the target". logits (S, N), target (S,)."""
    confidence, top = (logits / temperature).softmax(-1).max(-1)
    return calibration(confidence.numpy(), (top == target).numpy())


def top1_ece(logits: torch.Tensor, target: torch.Tensor, temperature: float) -> float:
    return top1_calibration(logits, target, temperature)["ece"]


OBJECTIVES = {"nll": nll, "top1_ece": top1_ece}


def fit_temperature(logits: torch.Tensor, target: torch.Tensor, objective: str = "nll") -> float:
    """The T in [0.05, 20] minimising `objective` on validation: a log-spaced grid, then a finer
    one around its best point. NLL is smooth and unimodal in log T, so this needs no optimiser;
    binned ECE is piecewise but the grid finds its minimum to the grid's step."""
    loss = OBJECTIVES[objective]
    grid = np.logspace(np.log10(0.05), np.log10(20.0), 61)
    best = min(grid, key=lambda t: loss(logits, target, t))
    fine = best * np.logspace(-0.05, 0.05, 41)
    return float(min(fine, key=lambda t: loss(logits, target, t)))


def fold_temperature(model: VADv2, temperature: float) -> None:
    """logits / T, folded into the last Linear of the score MLP (its output is the logit)."""
    last = model.planner.score[-1]
    with torch.no_grad():
        last.weight /= temperature
        last.bias /= temperature
