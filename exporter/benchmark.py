"""Planner latency: PyTorch eager vs onnxruntime fp32, int8 and int8_rerank, and FLOP utilisation against this
machine's measured matmul peak. A benchmark, not a test: it prints a table (and --json).

    python -m vadv2.exporter.benchmark MODEL_DIR CHECKPOINT [--threads 2] [--runs 30]
        [--reference EARLIER_PLANNER.onnx] [--provider cpu|cuda|tensorrt]

FLOPs are counted by PyTorch's FlopCounterMode on the graph's own computation (the vocabulary
tokens precomputed, as exported); the peak is the best of large fp32 MatMuls run by onnxruntime
itself with the same thread count, so utilisation compares like with like. The engines are timed
in turns (a few runs each, round after round), so a slow spell of a shared machine falls on all
of them and the ratios to fp32 hold within the run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper
from torch.utils.flop_counter import FlopCounterMode

from vadv2.contract.arguments import integer_at_least
from vadv2.contract.manifest import QUANTISED_VARIANTS, Manifest, planner_key
from vadv2.contract.sessions import PROVIDERS, ort_session
from vadv2.models.checkpoint import load_checkpoint
from vadv2.models.scene_tokens import SceneTokens


def median_ms(fn, runs: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1000)
    return statistics.median(times)


def interleaved_median_ms(fns: dict, runs: int, block: int = 5) -> dict[str, float]:
    """Median ms per engine, timed in turns of `block` runs. Each turn starts with one untimed
    run: the engine before it may still hold the cores (onnxruntime's threads spin after a run)."""
    times: dict[str, list[float]] = {name: [] for name in fns}
    for fn in fns.values():
        for _ in range(2):
            fn()
    while min(len(t) for t in times.values()) < runs:
        for name, fn in fns.items():
            fn()
            for _ in range(block):
                t = time.perf_counter()
                fn()
                times[name].append((time.perf_counter() - t) * 1000)
    return {name: statistics.median(t) for name, t in times.items()}


def matmul_peak_gflops(threads: int, tmp: Path, runs: int, provider: str = "cpu") -> float:
    """Best fp32 GFLOP/s of onnxruntime MatMuls of the planner's sizes and larger."""
    best = 0.0
    for m, k, n in [(4096, 256, 512), (8192, 512, 512), (4096, 1024, 1024)]:
        a = helper.make_tensor_value_info("a", TensorProto.FLOAT, [m, k])
        b = helper.make_tensor(
            "b",
            TensorProto.FLOAT,
            [k, n],
            np.random.default_rng(0).normal(size=(k, n)).astype(np.float32).ravel(),
        )
        y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [m, n])
        graph = helper.make_graph([helper.make_node("MatMul", ["a", "b"], ["y"])], "mm", [a], [y], [b])
        path = tmp / f"mm_{m}_{k}_{n}.onnx"
        onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))
        sess = ort_session(path, threads, provider)
        x = np.random.default_rng(1).normal(size=(m, k)).astype(np.float32)
        ms = median_ms(lambda sess=sess, x=x: sess.run(None, {"a": x}), runs)
        best = max(best, 2 * m * k * n / (ms / 1000) / 1e9)
    return best


def planner_feeds(model, b: int) -> tuple[dict, SceneTokens, torch.Tensor, torch.Tensor]:
    c = model.config
    g = torch.Generator().manual_seed(0)
    tokens = {grp.name: torch.randn(b, grp.size, c.d_model, generator=g) for grp in c.active_groups}
    masks = {k: torch.ones(v.shape[:2], dtype=torch.bool) for k, v in tokens.items()}
    navi = torch.zeros(b, len(c.navi_classes))
    navi[:, 0] = 1
    ego = torch.randn(b, len(c.ego_state_fields), generator=g)
    feeds = {
        "navi": navi.numpy(),
        "ego_state": ego.numpy(),
        "candidates": np.zeros((b, 0, c.num_waypoints, 2), np.float32),
    }
    for k in tokens:
        feeds[f"{k}_tokens"], feeds[f"{k}_mask"] = tokens[k].numpy(), masks[k].numpy()
    return feeds, SceneTokens(tokens, masks), navi, ego


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m vadv2.exporter.benchmark", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("model_dir", help="vadv2-export output directory")
    p.add_argument("checkpoint", help="the checkpoint it was exported from (for the PyTorch eager column)")
    p.add_argument(
        "--threads", type=integer_at_least(1), default=2, help="threads for every engine (default 2)"
    )
    p.add_argument(
        "--runs",
        type=integer_at_least(1),
        default=30,
        help="timed runs per cell; the median is reported (default 30)",
    )
    p.add_argument("--json", help="also write the figures here")
    p.add_argument(
        "--provider",
        default="cpu",
        choices=sorted(PROVIDERS),
        help="onnxruntime execution provider for every graph (default cpu; cuda and tensorrt need onnxruntime-gpu)",
    )
    p.add_argument(
        "--reference",
        help="an earlier planner graph of the same checkpoint (e.g. the export before a rewrite), "
        "timed in the same turns and reported as a ratio too",
    )
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    model_dir = Path(args.model_dir)
    manifest = Manifest.load(model_dir)
    parity = manifest.parity
    model, _ = load_checkpoint(args.checkpoint)
    planner = model.planner
    with torch.no_grad():
        vocab_tokens = planner.planning_token(planner.vocabulary)
    with tempfile.TemporaryDirectory() as tmp:
        peak = matmul_peak_gflops(args.threads, Path(tmp), args.runs, args.provider)
    engines = {"onnxruntime fp32": manifest.path_of("planner")}
    for variant in QUANTISED_VARIANTS:
        if planner_key(variant) in manifest.files:
            engines[f"onnxruntime {variant}"] = manifest.path_of(planner_key(variant))
    if args.reference:
        engines["reference graph"] = Path(args.reference).resolve()
    rows = []
    for b in (1, 8):
        feeds, scene, navi, ego = planner_feeds(model, b)
        with FlopCounterMode(display=False) as counter:
            planner.score_tokens(vocab_tokens.detach(), scene, navi, ego)
        flops = counter.get_total_flops()

        def eager(scene=scene, navi=navi, ego=ego):
            with torch.no_grad():
                planner(scene, navi, ego)

        fns = {"PyTorch eager": eager}
        for name, path in engines.items():
            sess = ort_session(model_dir / path, args.threads, args.provider)
            fns[name] = lambda sess=sess, feeds=feeds: sess.run(None, feeds)
        for name, ms in interleaved_median_ms(fns, args.runs).items():
            rows.append({"engine": name, "batch": b, "median_ms": ms, "gflop": flops / 1e9})
        del fns  # the sessions of this batch size
    for r in rows:
        r["gflops"] = r["gflop"] / (r["median_ms"] / 1000)
        r["of_fp32_peak"] = r["gflops"] / peak
    print(f"matmul peak (onnxruntime fp32 on {args.provider}, {args.threads} threads): {peak:.0f} GFLOP/s")  # noqa: T201
    if args.reference:
        print(f"reference graph: {args.reference}")  # noqa: T201
    fp32 = {r["batch"]: r["median_ms"] for r in rows if r["engine"] == "onnxruntime fp32"}
    ref = {r["batch"]: r["median_ms"] for r in rows if r["engine"] == "reference graph"}
    for r in rows:
        r["vs_fp32"] = r["median_ms"] / fp32[r["batch"]]
        if ref:
            r["vs_reference"] = r["median_ms"] / ref[r["batch"]]
    print(
        f"{'engine':<24} {'batch':>5} {'median ms':>10} {'vs fp32':>8} {'vs ref':>7} {'GFLOP':>7} {'GFLOP/s':>8} {'of peak':>8}"
    )  # noqa: T201
    for r in rows:
        vs_ref = f"{r['vs_reference']:>6.3f}x" if ref else f"{'-':>7}"
        print(
            f"{r['engine']:<24} {r['batch']:>5} {r['median_ms']:>10.2f} {r['vs_fp32']:>7.3f}x {vs_ref} {r['gflop']:>7.2f} {r['gflops']:>8.0f} {r['of_fp32_peak']:>8.1%}"
        )  # noqa: T201
    for key in ("planner_fp32", "planner_int8", "planner_int8_rerank"):
        q = getattr(parity, key)
        if q is not None:
            gate = "; ".join(q.gate_failures()) or "passes"
            conflict = (
                ""
                if q.conflict_decision_flips is None
                else f"conflict decisions flipped {q.conflict_decision_flips:.1%} at {q.conflict_threshold}, "
            )
            print(
                f"{key}: top-1 agreement {q.top1_agreement:.1%}, near-tie agreement {q.near_tie_agreement:.1%}, "  # noqa: T201
                f"|delta top-1 p| p99 {q.delta_top1_probability_p99:.3f}, decisions flipped {q.decision_flips:.1%} at {q.threshold}, {conflict}"
                f"top-10 overlap {q.top10_overlap_mean:.2f} (min {q.top10_overlap_min}), max |logit diff| {q.max_abs_logit_diff:.2e} "
                f"on {q.samples} {parity.source}; gate: {gate}"
            )
    if args.json:
        figures = {
            "peak_gflops": peak,
            "threads": args.threads,
            "provider": args.provider,
            "reference": args.reference,
            "rows": rows,
            "parity": parity.model_dump(),
        }
        Path(args.json).write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
