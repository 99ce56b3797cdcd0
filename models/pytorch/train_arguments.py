"""`vadv2-train`'s command line (the trainer is `train.py`): data and run folder, the planner and
vocabulary, the schedule, and where a run starts from (--resume, --init)."""

from __future__ import annotations

import argparse

from vadv2.contract.arguments import integer_at_least, non_negative_number, positive_numbers

from .vocabulary import VOCAB_METHODS


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="vadv2-train",
        description="Train VADv2 (or the deterministic baseline) on vadv2-data demonstrations.",
    )
    p.add_argument(
        "--data",
        default="data/demos",
        help="vadv2-data folder, or several comma-separated (demonstrations + recovery rounds) (default data/demos)",
    )
    p.add_argument("--out", default="runs/vadv2", help="run folder for checkpoints, vocabulary and logs")
    p.add_argument(
        "--planner",
        choices=["probabilistic", "deterministic"],
        default="probabilistic",
        help="VADv2 or the regression ablation",
    )
    p.add_argument(
        "--vocabulary",
        help="reuse this vocabulary .npy (e.g. the probabilistic run's) instead of building one",
    )
    p.add_argument(
        "--vocab-method",
        choices=VOCAB_METHODS,
        help="draw the vocabulary from the training trajectories this way (default kmedoids; with --init: "
        "replace the checkpoint's vocabulary by a new one drawn from this run's data)",
    )
    p.add_argument("--tiny", action="store_true", help="the tiny test configuration (CI)")
    p.add_argument("--vocab-size", type=integer_at_least(2), help="override N")
    p.add_argument(
        "--train-vocab-subset",
        type=integer_at_least(0),
        help="override the vocabulary entries scored per training batch (0: all)",
    )
    p.add_argument(
        "--token-encoding",
        choices=["paper", "vad"],
        help="Eq. 2's frequency ladder: as printed in the paper, or as in the official VAD code (default: the config's)",
    )
    p.add_argument(
        "--conflict-headway",
        type=positive_numbers,
        help="comma-separated seconds, e.g. 0.5,1.0: a trajectory that would touch an agent within them at "
        "both cars' velocities is a conflict too (closing too fast, a gap too small); '' for overlaps only "
        "(default: the config's, or --init's checkpoint's)",
    )
    p.add_argument(
        "--conflict-brake",
        type=non_negative_number,
        metavar="M_PER_S2",
        help="a trajectory that ends the horizon closing on a car in its path faster than braking this hard "
        "absorbs in the gap left is a conflict too (too fast for the gap); 0 for off "
        "(default: the config's 0, or --init's checkpoint's)",
    )
    p.add_argument(
        "--conflict-weight",
        type=non_negative_number,
        help="w_c of Eq. 7, the conflict loss's weight against the distribution loss's 1 (default: the "
        "config's, 1, or --init's checkpoint's)",
    )
    p.add_argument(
        "--epochs", type=integer_at_least(1), default=8, help="passes over the training split (default 8)"
    )
    p.add_argument(
        "--max-steps",
        type=integer_at_least(0),
        default=0,
        help="stop after this many optimizer steps in all (0: no limit)",
    )
    p.add_argument(
        "--batch-size", type=integer_at_least(1), default=64, help="samples per step per process (default 64)"
    )
    p.add_argument(
        "--lr", type=non_negative_number, default=5e-4, help="peak AdamW learning rate (default 5e-4)"
    )
    p.add_argument(
        "--weight-decay", type=non_negative_number, default=0.01, help="AdamW weight decay (default 0.01)"
    )
    p.add_argument(
        "--warmup-steps",
        type=integer_at_least(0),
        default=200,
        help="linear warm-up steps before the cosine decay (default 200)",
    )
    p.add_argument(
        "--precision",
        choices=["auto", "bf16", "fp32"],
        default="auto",
        help="autocast precision for the forward pass; auto: bf16 on a GPU or a CPU with bf16 kernels "
        "(AVX-512, AMX), else fp32 (default auto)",
    )
    p.add_argument(
        "--val-samples",
        type=integer_at_least(1),
        default=2000,
        help="validation samples evaluated each epoch (default 2000)",
    )
    p.add_argument("--seed", type=integer_at_least(0), default=0, help="random seed (default 0)")
    p.add_argument(
        "--threads",
        type=integer_at_least(0),
        default=0,
        help="torch threads per process (0: cores / processes)",
    )
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt and OUT/resume.pt")
    p.add_argument(
        "--init",
        help="start from this checkpoint's config, vocabulary, weights and ego normalisation with a fresh optimizer "
        "and schedule (a DAgger round fine-tunes the previous round's model on the aggregated data); "
        "--vocabulary or --vocab-method give it a new vocabulary of the same size",
    )
    return p.parse_args(argv)
