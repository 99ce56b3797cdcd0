"""The run's vocabulary (k-medoids from the training trajectories by default, with FTS and k-means
beside it for the paper's sampling table) and its training labels (best-matching entry and conflict bits per
sample), each cached in the run folder."""

from __future__ import annotations

import hashlib
import logging
import os
import time
from pathlib import Path

import numpy as np
import torch.distributed as dist

from vadv2.contract.config import VADv2Config
from vadv2.contract.conflict import LANE_CHANGE_Y

from .data.dataset import DemoSplit, compute_labels
from .vocabulary import (
    VOCAB_METHODS,
    build_vocabulary,
    discretization_error,
    load_vocabulary,
    save_vocabulary,
    snap_to_demonstrations,
)

log = logging.getLogger("vadv2.train")


def prepare_vocabulary(args, config: VADv2Config, train: DemoSplit, out: Path) -> np.ndarray:
    """The run's vocabulary: --vocabulary's file, or drawn from the training trajectories by
    --vocab-method, with every method's discretisation error beside it (the paper's sampling
    table). Cached in the run folder, where --init also leaves its checkpoint's vocabulary."""
    path = out / "vocabulary.npy"
    if args.vocabulary:
        vocab, _ = load_vocabulary(args.vocabulary)
        if path.resolve() != Path(args.vocabulary).resolve():
            save_vocabulary(path, vocab, config.dt, {"method": "reused", "source": str(args.vocabulary)})
        return vocab
    if path.exists():
        return load_vocabulary(path)[0]
    actions = train.arrays["trajectory"]
    drawn = {m: build_vocabulary(actions, config.vocab_size, m, seed=args.seed) for m in ("fts", "kmeans")}
    # k-medoids is that k-means snapped to demonstrations: fitted once, not again for it.
    drawn["kmedoids"] = snap_to_demonstrations(actions, drawn["kmeans"])
    report = {m: discretization_error(actions, v) for m, v in drawn.items()}
    method = args.vocab_method or VOCAB_METHODS[0]
    save_vocabulary(
        path,
        drawn[method],
        config.dt,
        {"method": method, "seed": args.seed, "source": args.data, "report": report},
    )
    log.info(
        "vocabulary (%s): avg / max L2 %s",
        method,
        ", ".join(f"{m} {r['avg_l2']:.3f} / {r['max_l2']:.3f} m" for m, r in report.items()),
    )
    return drawn[method]


def prepare_labels(
    split: DemoSplit, vocab: np.ndarray, config: VADv2Config, path: Path, workers: int
) -> dict[str, np.ndarray]:
    # Headway labels also depend on the waypoint spacing and the lane-change rule, stopping-gap
    # labels on the spacing. Without either, the key is the one overlap-only labels always had.
    rules = (
        np.asarray([*config.conflict_headway_s, config.dt, LANE_CHANGE_Y], np.float64).tobytes()
        if config.conflict_headway_s
        else b""
    )
    if config.conflict_brake > 0:
        rules += np.asarray([config.conflict_brake, config.dt], np.float64).tobytes() + b"brake"
    # The deterministic planner's regression loss never reads conflicts: it skips labelling them.
    conflicts = config.planner == "probabilistic"
    key = hashlib.sha256(
        vocab.tobytes() + split.arrays["trajectory"].tobytes() + rules + bytes([conflicts])
    ).hexdigest()[:16]
    if path.exists():
        with np.load(path) as cached:
            if str(cached["key"]) == key:
                return {k: cached[k] for k in ("target_index", "conflict_bits")}
    start = time.perf_counter()
    labels = compute_labels(
        split, vocab, workers, config.dt, config.conflict_headway_s, config.conflict_brake, conflicts
    )
    np.savez(path, key=key, **labels)
    what = "conflict labels" if conflicts else "best matches (no conflicts: deterministic planner)"
    log.info("%s for %d samples in %.0f s -> %s", what, len(split), time.perf_counter() - start, path)
    return labels


def build_labels(
    args, config: VADv2Config, train: DemoSplit, val: DemoSplit, out: Path, rank: int, world: int
):
    """(vocabulary, train labels, val labels). Rank 0 builds the vocabulary and labels; the
    others wait and read the cached files."""
    if rank == 0:
        vocab = prepare_vocabulary(args, config, train, out)
        workers = os.cpu_count() or 1
        train_labels = prepare_labels(train, vocab, config, out / "labels-train.npz", workers)
        val_labels = prepare_labels(val, vocab, config, out / "labels-val.npz", workers)
    if world > 1:
        dist.barrier()
    if rank != 0:
        vocab = load_vocabulary(out / "vocabulary.npy")[0]
        train_labels = prepare_labels(train, vocab, config, out / "labels-train.npz", 1)
        val_labels = prepare_labels(val, vocab, config, out / "labels-val.npz", 1)
    return vocab, train_labels, val_labels
