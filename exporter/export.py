"""`vadv2-export CHECKPOINT`: a checkpoint -> a versioned ONNX model directory the service loads.

<out>/<name>/<version>/
    planner.onnx        scene tokens + navi + ego state (+ candidates) -> vocabulary scores
    encoder.onnx        sensor images -> scene tokens + agent / map predictions
    vocabulary.npy      (N, T, 2) float32, ego frame, metres
    manifest.json       config, I/O specs, checksums, versions, parity
    planner.int8.onnx   the dynamically quantised planner, where it passes the parity gate
    planner.int8_rerank.onnx   int8 over the vocabulary, its top entries rescored in fp32, where it passes
    *.opt.onnx          with --optimize: onnxruntime-optimised graphs, saved offline
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from vadv2.contract.arguments import (
    integer_at_least,
    model_name,
    probability,
    refine_tolerance,
    version_number,
)
from vadv2.contract.manifest import (
    DEFAULT_CONFIDENCE_THRESHOLD,
    QUANTISED_VARIANTS,
    FileEntry,
    GraphSpec,
    Manifest,
    Parity,
    PostSolver,
    SourceCheckpoint,
    Switching,
    planner_key,
    sha256_file,
)
from vadv2.contract.post_solver import missing_state_fields
from vadv2.contract.sessions import ort_session
from vadv2.models.checkpoint import CheckpointError, load_checkpoint
from vadv2.models.model import VADv2

from .graphs import (
    RERANK_K,
    EncoderGraph,
    PlannerGraph,
    RerankPlannerGraph,
    encoder_inputs,
    encoder_outputs,
    planner_inputs,
    planner_outputs,
)
from .parity import ParityError, encoder_parity, parity_inputs, planner_parity
from .quantize import quantize_first_pass, quantize_int8

log = logging.getLogger("vadv2.export")

OPSET = 17
DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[1] / "models" / "default" / "vadv2.pt"


def _dynamic_axes(specs: list[dict]) -> dict[str, dict[int, str]]:
    return {s["name"]: {i: d for i, d in enumerate(s["shape"]) if isinstance(d, str)} for s in specs}


def export_graph(
    module: torch.nn.Module,
    example: tuple,
    inputs: list[dict],
    outputs: list[dict],
    path: Path,
    dynamic_outputs: bool = True,
) -> None:
    out_axes = _dynamic_axes(outputs) if dynamic_outputs else {o["name"]: {0: "B"} for o in outputs}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation and tracer notes
        torch.onnx.export(
            module,
            example,
            str(path),
            input_names=[s["name"] for s in inputs],
            output_names=[s["name"] for s in outputs],
            dynamic_axes={**_dynamic_axes(inputs), **out_axes},
            opset_version=OPSET,
            do_constant_folding=True,
            dynamo=False,
        )
    fold_constants(path)
    import onnx

    onnx.checker.check_model(onnx.load(str(path)), full_check=True)


def fold_constants(path: Path) -> None:
    """Fold everything computed from constants alone (the exporter leaves e.g. the first stage's
    query projection of the vocabulary as a Gemm on two initializers) with onnxruntime's basic
    level: standard-ONNX rewrites only, so the file stays portable."""
    tmp = path.with_suffix(".folded.onnx")
    ort_session(path, level="basic", save_to=tmp)
    tmp.replace(path)


def next_version(root: Path) -> str:
    versions = [int(p.name) for p in root.glob("*") if p.is_dir() and p.name.isdigit()]
    return str(max(versions, default=0) + 1)


def optimize_offline(src: Path, dst: Path) -> None:
    """Save onnxruntime's extended-level optimised graph: the service then starts without
    re-optimising (the extended level is portable across CPUs, unlike the layout level)."""
    ort_session(src, level="extended", save_to=dst)


def export(
    checkpoint: Path,
    out: Path,
    name: str,
    version: str | None,
    int8: bool,
    optimize: bool,
    data: Path | None,
    samples: int,
    force: bool = False,
    switching: Switching | None = None,
    post_solver: PostSolver | None = None,
) -> Path:
    """Writes OUT/NAME/VERSION. With `int8`, the quantised planner is measured against PyTorch and
    written only if it passes the parity gate (or with `force`); its figures are recorded either way.
    `switching` is the model's rule, recorded for the service; parity counts the decisions each
    graph flips under it (default: the old global rule, 0.2 and no conflict switching).
    `post_solver` is the refinement the service applies where a request names none (default: none)."""
    switching = switching or Switching()
    post_solver = post_solver or PostSolver()
    rule = (switching.confidence_threshold, switching.conflict_threshold)
    model, provenance = load_checkpoint(checkpoint)
    model = model.float().eval()
    if post_solver.refine_tolerance > 0 and (reason := missing_state_fields(model.config.ego_state_fields)):
        raise ValueError(f"--refine-tolerance: {reason}")  # before minutes of parity, not after
    root = out / name
    version = version or next_version(root)
    target = root / version
    if target.exists() and any(target.iterdir()):
        raise FileExistsError(f"{target} already exists and is not empty; pick another --version")
    inputs = parity_inputs(model, data, samples)  # images, navi, ego, candidates
    if len(inputs[0]) < samples:
        log.warning(
            "parity on %d samples, not the %d asked for: the data's val split holds no more",
            len(inputs[0]),
            samples,
        )
    created = not target.exists()
    target.mkdir(parents=True, exist_ok=True)  # after the inputs: a bad --data leaves no empty version
    try:
        _write_graphs(model, target, inputs)
    except Exception:
        # A refused model (the deterministic baseline, say) leaves no version behind, so the next
        # export does not skip a number.
        if created:
            shutil.rmtree(target, ignore_errors=True)
        raise
    images = inputs[0]
    measured = {
        "source": "validation samples" if data else "seeded random scenes",
        "encoder": encoder_parity(model, target / "encoder.onnx", images),
        "planner_fp32": planner_parity(
            model, ort_session(target / "planner.onnx"), "planner.onnx", *inputs, True, *rule
        ),
    }
    files = {"planner": "planner.onnx", "encoder": "encoder.onnx", "vocabulary": "vocabulary.npy"}
    if int8:
        measured.update(_gated_variants(model, target, inputs, rule, force, files))
    if optimize:
        for key in [k for k in files if k != "vocabulary"]:
            dst = files[key].replace(".onnx", ".opt.onnx")
            optimize_offline(target / files[key], target / dst)
            files[f"{key}_optimized"] = dst
    _write_manifest(
        model,
        target,
        name,
        version,
        checkpoint,
        provenance,
        files,
        Parity(**measured),
        switching,
        post_solver,
    )
    return target


def _write_graphs(model: VADv2, target: Path, inputs: tuple[np.ndarray, ...]) -> None:
    """planner.onnx, encoder.onnx and vocabulary.npy, traced on two of the parity samples."""
    images = inputs[0]
    start = time.perf_counter()
    export_graph(
        PlannerGraph(model),
        _planner_example(model, inputs),
        planner_inputs(model),
        planner_outputs(model),
        target / "planner.onnx",
    )
    # The encoder's token counts are fixed by its architecture; only the batch is dynamic.
    export_graph(
        EncoderGraph(model),
        (torch.from_numpy(images[:2]),),
        encoder_inputs(model),
        encoder_outputs(model),
        target / "encoder.onnx",
        dynamic_outputs=False,
    )
    np.save(target / "vocabulary.npy", model.vocabulary.numpy().astype(np.float32))
    log.info("exported graphs in %.1f s", time.perf_counter() - start)


def _gated_variants(
    model: VADv2, target: Path, inputs: tuple, rule: tuple[float, float], force: bool, files: dict[str, str]
) -> dict:
    """Writes the quantised planners (int8: all of planner.onnx; int8_rerank: the first pass of
    RerankPlannerGraph), measures each against PyTorch, and keeps a file (adds it to `files`)
    only if it passes the gate (or with `force`). Returns the Parity fields they fill."""
    quantize_int8(target / "planner.onnx", target / "planner.int8.onnx")
    fused = target / "planner.rerank.fp32.onnx"  # intermediate: only its quantised form is kept
    export_graph(
        RerankPlannerGraph(model),
        _planner_example(model, inputs),
        planner_inputs(model),
        planner_outputs(model),
        fused,
    )
    quantize_first_pass(fused, target / "planner.int8_rerank.onnx", model.config.vocab_size)
    fused.unlink()
    out = {"rerank_k": min(RERANK_K, model.config.vocab_size)}
    for variant in QUANTISED_VARIANTS:
        name = f"planner.{variant}.onnx"
        figures = planner_parity(model, ort_session(target / name), name, *inputs, False, *rule)
        failures = figures.gate_failures()
        if not failures or force:
            files[planner_key(variant)] = name
            figures = figures.model_copy(update={"forced": bool(failures)})
        else:
            (target / name).unlink()
        out[f"planner_{variant}"] = figures
        log.log(
            logging.WARNING if failures else logging.INFO,
            "%s planner: %s",
            variant,
            "passes the parity gate"
            if not failures
            else f"fails the parity gate ({'; '.join(failures)}): {'written anyway (--force)' if force else 'not written'}",
        )
    return out


def _planner_example(model: VADv2, inputs: tuple[np.ndarray, ...]) -> tuple[torch.Tensor, ...]:
    """Planner graph inputs for tracing: two of the parity samples' scene tokens and features."""
    images, navi, ego, candidates = inputs
    with torch.no_grad():
        scene, _ = model.scene_encoder(torch.from_numpy(images[:2]))
    example = [t for g in model.config.active_groups for t in (scene.tokens[g.name], scene.masks[g.name])]
    return (*example, *(torch.from_numpy(a[:2]) for a in (navi, ego, candidates)))


def _write_manifest(
    model: VADv2,
    target: Path,
    name: str,
    version: str,
    checkpoint: Path,
    provenance: dict,
    files: dict[str, str],
    parity: Parity,
    switching: Switching,
    post_solver: PostSolver,
) -> None:
    import onnx
    import onnxruntime

    entries = {
        k: FileEntry(path=v, sha256=sha256_file(target / v), bytes=(target / v).stat().st_size)
        for k, v in files.items()
    }
    Manifest(
        name=name,
        version=version,
        created=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        checksum=Manifest.combined_checksum(entries),
        source_checkpoint=SourceCheckpoint(
            path=str(checkpoint), sha256=sha256_file(checkpoint), provenance=_summary(provenance)
        ),
        config=model.config,
        planner=GraphSpec(inputs=planner_inputs(model), outputs=planner_outputs(model)),
        encoder=GraphSpec(inputs=encoder_inputs(model), outputs=encoder_outputs(model)),
        files=entries,
        opset=OPSET,
        versions={
            "torch": torch.__version__,
            "onnx": onnx.__version__,
            "onnxruntime": onnxruntime.__version__,
            "numpy": np.__version__,
        },
        parity=parity,
        switching=switching,
        post_solver=post_solver,
    ).write(target)


def _summary(provenance: dict) -> dict:
    keep = ("code_version", "data", "data_manifest_sha256", "seed", "world_size", "calibration")
    out = {k: provenance[k] for k in keep if k in provenance}
    if "metrics" in provenance:
        out["metrics"] = provenance["metrics"]
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="vadv2-export",
        description="Export a VADv2 checkpoint to an ONNX model directory for vadv2-serve.",
    )
    parser.add_argument(
        "checkpoint",
        nargs="?",
        default=str(DEFAULT_CHECKPOINT),
        help=f"checkpoint written by vadv2-train (default: the shipped {DEFAULT_CHECKPOINT.name})",
    )
    parser.add_argument(
        "--out",
        default="runs/model_repository",
        help="repository root; writes OUT/NAME/VERSION (default runs/model_repository)",
    )
    parser.add_argument("--name", type=model_name, default="vadv2", help="model name (default vadv2)")
    parser.add_argument(
        "--version", type=version_number, help="version folder (default: one above the highest existing)"
    )
    parser.add_argument(
        "--no-int8",
        dest="int8",
        action="store_false",
        help="skip the dynamically quantised planner (by default it is measured, and written if it passes the parity gate)",
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="write a variant that fails the parity gate anyway (for study: the service still refuses to serve it)",
    )
    parser.add_argument(
        "--threshold",
        type=probability,
        default=DEFAULT_CONFIDENCE_THRESHOLD,
        help="the model's switching threshold: the top-1 probability below which the service falls back "
        f"by default, and where parity counts flipped decisions (default {DEFAULT_CONFIDENCE_THRESHOLD})",
    )
    parser.add_argument(
        "--conflict-threshold",
        type=probability,
        default=1.0,
        help="the model's conflict threshold: the conflict mass above which the service falls back by "
        "default on image requests (default 1: never)",
    )
    parser.add_argument(
        "--refine-tolerance",
        type=refine_tolerance,
        default=0.0,
        help="the model's post-solver tolerance (m): the service refines every plan's top-1 with it where a "
        "request names no refine_tolerance; needs ego_state speed, accel_x and accel_y (default 0: only when asked)",
    )
    parser.add_argument(
        "--optimize",
        action="store_true",
        help="also save onnxruntime-optimised graphs so the service starts faster",
    )
    parser.add_argument(
        "--data",
        help="vadv2-data folder: check parity on its validation samples (default: seeded random scenes)",
    )
    parser.add_argument(
        "--parity-samples",
        type=integer_at_least(1),
        default=256,
        help="samples for the parity checks and gate (default 256)",
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    torch.set_num_threads(max(torch.get_num_threads(), 1))
    try:
        target = export(
            Path(args.checkpoint),
            Path(args.out),
            args.name,
            args.version,
            args.int8,
            args.optimize,
            Path(args.data) if args.data else None,
            args.parity_samples,
            args.force,
            Switching(confidence_threshold=args.threshold, conflict_threshold=args.conflict_threshold),
            PostSolver(refine_tolerance=args.refine_tolerance),
        )
    except (CheckpointError, ParityError, OSError, ValueError) as exc:  # OSError: --out is a file, ...
        print(f"vadv2-export: error: {exc}", file=sys.stderr)  # noqa: T201
        return 2
    print(target)  # noqa: T201  (the one line scripts read: where the model went)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
