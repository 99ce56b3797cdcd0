"""`vadv2-train`: build the vocabulary, label conflicts, and train VADv2 end to end.

    vadv2-train --data data/demos --out runs/vadv2            # the default model
    vadv2-train --data data/demos --out runs/det --planner deterministic
    torchrun --nproc-per-node 2 -m vadv2.models.train ...     # DDP (gloo on CPU, nccl on GPU)

Resumable: every epoch writes `last.pt` (the checkpoint format) and `resume.pt` (optimizer and
schedule state); `--resume` continues from them. `best.pt` keeps the lowest validation loss.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from vadv2.contract.config import VADv2Config, tiny_config
from vadv2.contract.features import FeatureSpec

from .checkpoint import load_checkpoint, save_checkpoint
from .data.dataset import BatchMaker, DemoSplit, data_folders, load_split
from .labels import build_labels
from .losses import sample_vocab_subset, vadv2_loss
from .metrics import collision_at, l2_at
from .model import VADv2
from .train_arguments import parse_args
from .vocabulary import save_vocabulary

log = logging.getLogger("vadv2.train")


def setup_distributed() -> tuple[int, int, torch.device]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return 0, 1, torch.device("cpu")
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    dist.init_process_group(backend)
    rank = dist.get_rank()
    device = (
        torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        if backend == "nccl"
        else torch.device("cpu")
    )
    if device.type == "cuda":
        torch.cuda.set_device(device)
    return rank, world, device


def lr_at(step: int, total: int, args) -> float:
    if step < args.warmup_steps:
        return args.lr * (step + 1) / args.warmup_steps
    progress = (step - args.warmup_steps) / max(total - args.warmup_steps, 1)
    return args.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0))))


def resolve_precision(precision: str, device: torch.device) -> str:
    """auto -> bf16 where it is fast, else fp32. On a CPU without bf16 kernels (oneDNN's, which
    need AVX-512) autocast emulates it: on an AVX2-only Zen 3 a training step took ~30x as long."""
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bf16"
    try:
        native = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        native = False
    return "bf16" if native else "fp32"


def autocast(args, device: torch.device):
    if args.precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


@torch.no_grad()
def validate(
    model: VADv2, make: BatchMaker, split: DemoSplit, index: np.ndarray, args, device
) -> dict[str, float]:
    """Validation losses (whole vocabulary scored) and open-loop top-1 metrics."""
    model.eval()
    config = model.config
    sums: dict[str, float] = {}
    plans = []
    for start in range(0, len(index), args.batch_size):
        batch = {k: v.to(device) for k, v in make(index[start : start + args.batch_size]).items()}
        with autocast(args, device):
            out, pred = model(batch["images"], batch["navi"], batch["ego_state"])
        out = out.float()
        pred = {k: v.float() for k, v in pred.items()}
        parts = vadv2_loss(config, out, pred, batch, batch["target_index"], None)
        for k, v in parts.items():
            sums[k] = sums.get(k, 0.0) + float(v) * len(batch["images"])
        plans.append(
            (model.vocabulary[out.logits.argmax(-1)] if out.logits is not None else out.trajectory)
            .cpu()
            .numpy()
        )
    model.train()
    metrics = {f"val_{k}": v / len(index) for k, v in sums.items()}
    pred_traj = np.concatenate(plans)
    sub = split.subset(index)
    metrics.update(l2_at(pred_traj, sub.arrays["trajectory"], config.dt))
    metrics.update(collision_at(pred_traj, sub.arrays, config.dt))
    return metrics


class UsageError(ValueError):
    """A flag combination or data folder training cannot use; main prints it in one line, exit 2."""


def build_config(args, out: Path) -> tuple[VADv2Config, VADv2 | None]:
    """The config from --tiny / the overrides, or from --init's checkpoint (whose vocabulary is
    then the run's); returns it with the --init model, if any."""
    if args.vocabulary and args.vocab_method:
        raise UsageError("give --vocabulary or --vocab-method, not both")
    init = load_checkpoint(args.init)[0] if args.init else None
    if init is not None:
        clashing = [f for f in ("tiny", "vocab_size", "token_encoding") if getattr(args, f)]
        if clashing or args.planner != init.config.planner:
            drop = ", ".join("--" + f.replace("_", "-") for f in clashing) or "--planner"
            raise UsageError(
                f"--init {args.init} fixes the config and planner ({init.config.planner}); drop {drop}"
            )
        if not (args.vocabulary or args.vocab_method):
            save_vocabulary(
                out / "vocabulary.npy",
                init.vocabulary.numpy(),
                init.config.dt,
                {"method": "reused", "source": str(args.init)},
            )
    config = init.config if init is not None else tiny_config() if args.tiny else VADv2Config()
    overrides = {
        "vocab_size": args.vocab_size,
        "train_vocab_subset": args.train_vocab_subset,
        "token_encoding": args.token_encoding,
        "conflict_headway_s": args.conflict_headway,
        "conflict_brake": args.conflict_brake,
        "conflict_weight": args.conflict_weight,
    }
    config = config.replace(planner=args.planner, **{k: v for k, v in overrides.items() if v is not None})
    if args.vocabulary:
        shape = np.load(args.vocabulary, mmap_mode="r").shape
        if shape != (config.vocab_size, config.num_waypoints, 2):
            raise UsageError(
                f"--vocabulary {args.vocabulary} has shape {shape}; the config needs "
                f"({config.vocab_size}, {config.num_waypoints}, 2)"
            )
    return config, init


def train_step(args, config, ddp, model, optimizer, batch, generator, step: int, total_steps: int, device):
    """One optimizer step; returns the loss parts."""
    vocab_index, local, correction = sample_vocab_subset(
        batch["target_index"].cpu(), config.vocab_size, config.train_vocab_subset, generator
    )
    vocab_index = None if vocab_index is None else vocab_index.to(device)
    with autocast(args, device):
        out_, pred = ddp(batch["images"], batch["navi"], batch["ego_state"], vocab_index)
    parts = vadv2_loss(
        config,
        out_.float(),
        {k: v.float() for k, v in pred.items()},
        batch,
        local.to(device),
        vocab_index,
        correction,
    )
    for g in optimizer.param_groups:
        g["lr"] = lr_at(step, total_steps, args)
    optimizer.zero_grad(set_to_none=True)
    parts["total"].backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
    optimizer.step()
    return parts


def save_epoch(
    args, out: Path, model, optimizer, metrics: dict, history: list, best: float, world: int
) -> float:
    """last.pt, best.pt when validation improved, and resume.pt; returns the best validation loss."""
    provenance = {
        "data": str(args.data),
        "data_manifest_sha256": {
            str(f): hashlib.sha256((f / "manifest.json").read_bytes()).hexdigest()
            for f in data_folders(args.data)
        },
        "seed": args.seed,
        "args": vars(args),
        "world_size": world,
        "metrics": metrics,
        "history": history,
    }
    save_checkpoint(out / "last.pt", model, provenance)
    if metrics["val_total"] < best:
        best = metrics["val_total"]
        save_checkpoint(out / "best.pt", model, provenance)
    torch.save(
        {
            "optimizer": optimizer.state_dict(),
            "epoch": metrics["epoch"],
            "step": metrics["step"],
            "best": best,
            "history": json.dumps(history),
        },
        out / "resume.pt",
    )
    return best


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    rank, world, device = setup_distributed()
    logging.basicConfig(
        level=logging.INFO if rank == 0 else logging.WARNING, format="%(asctime)s %(levelname)s %(message)s"
    )
    torch.set_num_threads(args.threads or max((os.cpu_count() or 2) // world, 1))
    args.precision = resolve_precision(args.precision, device)
    log.info("autocast precision %s", args.precision)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        train, val = load_split(args.data, "train"), load_split(args.data, "val")
        config, init = build_config(args, out)
        train.check_sensor(config.image_height, config.image_width, "the config")
        if len(train) < args.batch_size * world:
            # Batches are full ones only: otherwise the run takes no step and exits 0 untrained.
            raise UsageError(
                f"the training split has {len(train)} samples, fewer than one batch of {args.batch_size}"
                f"{f' x {world} processes' if world > 1 else ''}: lower --batch-size or add data"
            )
        drawn = (init is None and not args.vocabulary) or args.vocab_method
        if drawn and config.vocab_size > len(train):
            raise UsageError(
                f"cannot draw a vocabulary of {config.vocab_size} trajectories from {len(train)} training "
                "samples: lower --vocab-size, reuse one with --vocabulary, or add data"
            )
    except (FileNotFoundError, ValueError) as exc:  # UsageError, or a data folder that is not one
        print(f"vadv2-train: error: {exc}", file=sys.stderr)  # noqa: T201
        return 2
    spec = FeatureSpec.from_config(config)
    vocab, train_labels, val_labels = build_labels(args, config, train, val, out, rank, world)

    torch.manual_seed(args.seed)
    model = VADv2(config, torch.from_numpy(vocab))
    if init is not None:
        model.load_state_dict(init.state_dict())
        # A new vocabulary replaces the entries only. The planning-token standardisation stays the
        # checkpoint's: the token MLP was trained under it, and it is a fixed per-channel transform,
        # not a property of the entries (the model scores candidates through it too). Measured:
        # the round-3 model scored a k-medoids vocabulary zero-shot at val L2 3 s 0.329 m (0.431 m
        # on its own FTS one).
        model.vocabulary.copy_(torch.from_numpy(vocab))
    else:
        model.set_ego_normalization(torch.from_numpy(train.arrays["ego_state"]))
    model = model.to(device).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    steps_per_epoch = len(train) // (args.batch_size * world)
    total_steps = steps_per_epoch * args.epochs
    total_steps = min(args.max_steps, total_steps) if args.max_steps else total_steps
    start_epoch, step, history, best = 0, 0, [], float("inf")
    if args.resume and (out / "resume.pt").exists():
        resumed, _ = load_checkpoint(out / "last.pt")
        model.load_state_dict(resumed.state_dict())
        state = torch.load(out / "resume.pt", weights_only=True)
        optimizer.load_state_dict(state["optimizer"])
        start_epoch, step, best = int(state["epoch"]) + 1, int(state["step"]), float(state["best"])
        history = json.loads(state["history"])
        log.info("resumed at epoch %d, step %d", start_epoch, step)
    ddp = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model

    make_train = BatchMaker(train, train_labels, spec, config.vocab_size)
    make_val = BatchMaker(val, val_labels, spec, config.vocab_size)
    val_index = np.random.default_rng(0).permutation(len(val))[: args.val_samples]
    generator = torch.Generator().manual_seed(args.seed + 1000 * rank)
    log.info(
        "%d train / %d val samples, %d params, %d steps per epoch x %d processes",
        len(train),
        len(val),
        sum(p.numel() for p in model.parameters()),
        steps_per_epoch,
        world,
    )
    for epoch in range(start_epoch, args.epochs):
        if step >= total_steps:
            break
        perm = np.random.default_rng(args.seed + epoch).permutation(len(train))
        mine = perm[rank * steps_per_epoch * args.batch_size : (rank + 1) * steps_per_epoch * args.batch_size]
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch}", disable=rank != 0, mininterval=5)
        running: dict[str, float] = {}
        t0 = time.perf_counter()
        for i in bar:
            if step >= total_steps:
                break
            rows = mine[i * args.batch_size : (i + 1) * args.batch_size]
            batch = {k: v.to(device) for k, v in make_train(rows).items()}
            parts = train_step(
                args, config, ddp, model, optimizer, batch, generator, step, total_steps, device
            )
            step += 1
            for k, v in parts.items():
                v = float(v.detach())
                running[k] = 0.98 * running.get(k, v) + 0.02 * v
            bar.set_postfix({k: f"{v:.3f}" for k, v in running.items()})
        if rank == 0:
            metrics = validate(model, make_val, val, val_index, args, device)
            metrics.update(
                epoch=epoch,
                step=step,
                train_seconds=time.perf_counter() - t0,
                **{f"train_{k}": v for k, v in running.items()},
            )
            history.append(metrics)
            log.info("epoch %d: %s", epoch, json.dumps({k: round(v, 4) for k, v in metrics.items()}))
            best = save_epoch(args, out, model, optimizer, metrics, history, best, world)
        if world > 1:
            dist.barrier()
    if world > 1:
        dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
