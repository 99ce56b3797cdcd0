"""The one place onnxruntime sessions are made, so the service, the exporter's checks and the
benchmarks run a graph with the same options (one inter-op thread, sequential) on the same
execution provider."""

from __future__ import annotations

from pathlib import Path

# Fusions that make this graph slower on the CPU provider. SkipLayerNormFusion turns each residual
# Add + LayerNormalization into SkipLayerNormalization, whose CPU kernel took 1.4 ms per call over
# the (4096, 256) planning tokens against 0.2 ms for the unfused pair: disabling it made the
# int8_rerank planner 0.80x as long (onnxruntime 1.32, 2-core Xeon, A/B in one process).
DISABLED_OPTIMIZERS = ["SkipLayerNormFusion"]

# Execution providers by the name settings use, each with the ones it falls back to per node
# (an operator the first lacks runs on the next).
PROVIDERS = {
    "cpu": ["CPUExecutionProvider"],
    "cuda": ["CUDAExecutionProvider", "CPUExecutionProvider"],
    "tensorrt": ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"],
}


class ProviderUnavailable(RuntimeError):
    """The execution provider asked for is not in this onnxruntime build, or did not start."""


def ort_session(
    path: Path,
    threads: int = 0,
    provider: str = "cpu",
    level: str | None = None,
    save_to: Path | None = None,
):
    """An InferenceSession for `path` on `provider` (a PROVIDERS key). threads 0: onnxruntime's
    default. `level` ("basic", "extended", "all"; default all) and `save_to` write the optimised
    graph for offline use."""
    import onnxruntime as ort  # imported here: the contract itself must import without it

    if provider not in PROVIDERS:
        raise ValueError(f"unknown execution provider {provider!r}; one of {sorted(PROVIDERS)}")
    wanted = PROVIDERS[provider]
    available = ort.get_available_providers()
    if wanted[0] not in available:
        raise ProviderUnavailable(
            f"this onnxruntime ({ort.__version__}) has no {wanted[0]} (it has {', '.join(available)}); "
            "the cuda and tensorrt providers need the onnxruntime-gpu wheel and an NVIDIA driver"
        )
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
    session = ort.InferenceSession(str(path), opts, providers=wanted, disabled_optimizers=DISABLED_OPTIMIZERS)
    # onnxruntime falls back to the CPU quietly when a GPU provider fails to start (no driver, no
    # device): serving GPU latencies from the CPU would be a silent 10x, so refuse instead.
    if session.get_providers()[0] != wanted[0]:
        raise ProviderUnavailable(
            f"{wanted[0]} did not start (onnxruntime runs this session on {session.get_providers()[0]}); "
            "check the driver and that a device is visible"
        )
    return session
