"""The one place onnxruntime sessions are made, so the service, the exporter's checks and the
benchmarks run a graph with the same options (CPU provider, one inter-op thread, sequential)."""

from __future__ import annotations

from pathlib import Path

# Fusions that make this graph slower on the CPU provider. SkipLayerNormFusion turns each residual
# Add + LayerNormalization into SkipLayerNormalization, whose CPU kernel took 1.4 ms per call over
# the (4096, 256) planning tokens against 0.2 ms for the unfused pair: disabling it made the
# int8_rerank planner 0.80x as long (onnxruntime 1.32, 2-core Xeon, A/B in one process).
DISABLED_OPTIMIZERS = ["SkipLayerNormFusion"]


def cpu_session(path: Path, threads: int = 0, level: str | None = None, save_to: Path | None = None):
    """An InferenceSession for `path`. threads 0: onnxruntime's default. `level` ("basic",
    "extended", "all"; default all) and `save_to` write the optimised graph for offline use."""
    import onnxruntime as ort  # imported here: the contract itself must import without it

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    if level is not None:
        opts.graph_optimization_level = {
            "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
            "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
            "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
        }[level]
    if save_to is not None:
        opts.optimized_model_filepath = str(save_to)
    return ort.InferenceSession(
        str(path), opts, providers=["CPUExecutionProvider"], disabled_optimizers=DISABLED_OPTIMIZERS
    )
