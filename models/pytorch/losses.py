"""Training losses (paper Sec. 3.3) as free functions.

L = L_distribution + w_c L_conflict + w_a L_agent + w_m L_map  (Eq. 7, weights default to 1).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

from vadv2.contract.config import VADv2Config

from .model import HeadOutput


def distribution_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. 5: cross-entropy to the best-L2 vocabulary entry. logits (B, N), target (B,) int64."""
    return F.cross_entropy(logits, target)


def conflict_loss(logits: torch.Tensor, conflict: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. 6 made bounded: sum over conflicting trajectories of -log(1 - p(a)), batch mean.

    Eq. 6 as printed (sum of log p over conflicts) is unbounded below; -log(1 - p) has the same
    aim (push p(a) of conflicting actions to 0), is >= 0, and ~ p(a) for small p, so the total is
    about the probability mass on conflicting actions. The demonstrated action's best match is
    never a negative, even when discretisation makes it touch an agent.
    conflict: (B, N) bool; target: (B,) index of the best match.
    """
    negatives = conflict.clone()
    negatives[torch.arange(len(target)), target] = False
    log_p = logits.log_softmax(-1)
    # log(1 - p) computed stably from log p: log1p(-exp(log p)), clamped away from p = 1.
    log_not_p = torch.log1p(-log_p.exp().clamp(max=1 - 1e-6))
    return -(log_not_p * negatives).sum(-1).mean()


def sample_vocab_subset(
    target: torch.Tensor, vocab_size: int, subset: int, generator: torch.Generator | None = None
) -> tuple[torch.Tensor | None, torch.Tensor, torch.Tensor | None]:
    """Vocabulary entries to score this batch: every target plus uniformly drawn others, `subset`
    in all.

    Returns (vocab_index (S,), target positions within it (B,), logit correction (S,)). The
    correction is the sampled-softmax log(1/q) term: 0 for the targets (always included) and
    log((N - u) / (S - u)) for the u-less-S drawn entries, so the softmax over the subset estimates
    the softmax over all N that inference uses, and the top-1 probability stays calibrated.
    Returns (None, target, None) when the whole vocabulary is scored."""
    if subset <= 0 or subset >= vocab_size:
        return None, target, None
    targets = torch.unique(target)
    rest = torch.ones(vocab_size, dtype=torch.bool)
    rest[targets] = False
    pool = rest.nonzero().squeeze(1)
    extra = max(subset - len(targets), 0)
    picked = pool[torch.randperm(len(pool), generator=generator)[:extra]]
    index = torch.cat([targets, picked])
    local = torch.searchsorted(targets, target)  # targets are sorted and come first in `index`
    correction = torch.zeros(len(index))
    if extra:
        correction[len(targets) :] = float(torch.log(torch.tensor(len(pool) / extra)))
    return index, local, correction


def sigmoid_focal_loss(
    logits: torch.Tensor, targets: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0
) -> torch.Tensor:
    """Focal loss (Lin et al.) summed over elements; targets in {0, 1} with logits' shape."""
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return (alpha_t * (1 - p_t) ** gamma * ce).sum()


def hungarian_match(cost: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """cost (Q, G) -> (query indices, gt indices) of the minimum-cost one-to-one assignment."""
    rows, cols = linear_sum_assignment(cost.detach().float().cpu().numpy())
    return rows, cols


def agent_token_loss(pred: dict[str, torch.Tensor], target: dict[str, torch.Tensor]) -> torch.Tensor:
    """Detection (focal + L1 on box and velocity) and motion (minFDE mode L1 + mode focal) loss,
    after Hungarian matching of agent queries to ground-truth agents (VAD). Regression terms are
    mean L1 per matched element (metres, m/s, unit heading vector), so each is O(1 m)."""
    logits = pred["agent_logits"]  # (B, Q)
    cls_target = torch.zeros_like(logits)
    box_err, vel_err, motion_err, mode_loss = [], [], [], []
    num_gt = 0
    for i in range(logits.shape[0]):
        valid = target["agent_valid"][i]
        gt_box = target["agent_boxes"][i][valid]  # (G, 6)
        if len(gt_box) == 0:
            continue
        num_gt += len(gt_box)
        cost = torch.cdist(pred["agent_boxes"][i][:, :2], gt_box[:, :2], p=1) - logits[i].sigmoid()[:, None]
        q, g = hungarian_match(cost)
        cls_target[i, q] = 1.0
        box_err.append((pred["agent_boxes"][i][q] - gt_box[g]).abs().flatten())
        vel_err.append((pred["agent_velocity"][i][q] - target["agent_velocity"][i][valid][g]).abs().flatten())
        fut = target["agent_future"][i][valid][g]  # (G, T, 2)
        fut_valid = target["agent_future_valid"][i][valid][g]  # (G, T)
        modes = pred["agent_motion"][i][q]  # (G, K, T, 2)
        err = (modes - fut[:, None]).abs().sum(-1)  # (G, K, T)
        last = (fut_valid.cumsum(-1) * fut_valid).argmax(-1)  # last valid step per agent
        fde = err.gather(2, last[:, None, None].expand(-1, err.shape[1], 1)).squeeze(2)  # (G, K)
        best = fde.argmin(-1)
        motion_err.append(err[torch.arange(len(g)), best][fut_valid] / 2)
        mode_loss.append(
            sigmoid_focal_loss(pred["agent_mode_logits"][i][q], F.one_hot(best, modes.shape[1]).float())
        )
    norm = max(num_gt, 1)
    loss = sigmoid_focal_loss(logits, cls_target) / norm
    if box_err:
        loss = (
            loss + torch.cat(box_err).mean() + torch.cat(vel_err).mean() + torch.stack(mode_loss).sum() / norm
        )
        motion = torch.cat(motion_err)
        if len(motion):
            loss = loss + motion.mean()
    return loss


def map_token_loss(pred: dict[str, torch.Tensor], target: dict[str, torch.Tensor]) -> torch.Tensor:
    """MapTRv2-style: Hungarian matching of map queries to polylines, focal classification and
    mean point L1 (metres), where a polyline matches in whichever direction is closer (a lane read
    backwards is the same lane)."""
    logits = pred["map_logits"]  # (B, Q, C)
    cls_target = torch.zeros_like(logits)
    point_err = []
    num_gt = 0
    for i in range(logits.shape[0]):
        valid = target["map_valid"][i]
        gt = target["map_points"][i][valid]  # (G, P, 2)
        if len(gt) == 0:
            continue
        num_gt += len(gt)
        pts = pred["map_points"][i]  # (Q, P, 2)
        fwd = (pts[:, None] - gt[None]).abs().mean((-1, -2))  # (Q, G)
        bwd = (pts[:, None] - gt.flip(1)[None]).abs().mean((-1, -2))
        gt_cls = target["map_classes"][i][valid]
        cost = torch.minimum(fwd, bwd) - logits[i].sigmoid()[:, gt_cls]
        q, g = hungarian_match(cost)
        cls_target[i, q, gt_cls[g]] = 1.0
        point_err.append(torch.minimum(fwd[q, g], bwd[q, g]))
    loss = sigmoid_focal_loss(logits, cls_target) / max(num_gt, 1)
    if point_err:
        loss = loss + torch.cat(point_err).mean()
    return loss


def vadv2_loss(
    config: VADv2Config,
    output: HeadOutput,
    predictions: dict[str, torch.Tensor],
    batch: dict[str, torch.Tensor],
    local_target: torch.Tensor,
    vocab_index: torch.Tensor | None,
    correction: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """All loss parts and their weighted total. `vocab_index` / `correction` come from
    `sample_vocab_subset` when a subset was scored. For the deterministic planner the distribution
    and conflict terms are replaced by an L1 regression to the demonstrated trajectory."""
    parts: dict[str, torch.Tensor] = {}
    if output.logits is not None:
        conflict = batch["conflict"] if vocab_index is None else batch["conflict"][:, vocab_index]
        logits = output.logits if correction is None else output.logits + correction.to(output.logits.device)
        parts["distribution"] = distribution_loss(logits, local_target)
        parts["conflict"] = config.conflict_weight * conflict_loss(logits, conflict, local_target)
    else:
        parts["regression"] = F.l1_loss(output.trajectory, batch["target_trajectory"])
    parts["agent"] = config.agent_weight * agent_token_loss(predictions, batch)
    parts["map"] = config.map_weight * map_token_loss(predictions, batch)
    parts["total"] = sum(parts.values())
    return parts
