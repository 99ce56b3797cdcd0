"""The one session factory: providers are honoured or refused, never silently swapped."""

import onnxruntime as ort
import pytest

from vadv2.contract.sessions import PROVIDERS, ProviderUnavailable, ort_session


def test_cpu_session_runs_on_the_cpu_provider(tiny_model_dir):
    sess = ort_session(tiny_model_dir / "planner.onnx", 1)
    assert sess.get_providers() == ["CPUExecutionProvider"]


@pytest.mark.skipif("CUDAExecutionProvider" in ort.get_available_providers(), reason="a GPU build")
def test_a_gpu_provider_this_build_lacks_is_refused_by_name(tiny_model_dir):
    for provider in ("cuda", "tensorrt"):
        with pytest.raises(ProviderUnavailable, match=PROVIDERS[provider][0]) as exc:
            ort_session(tiny_model_dir / "planner.onnx", 1, provider)
        assert "onnxruntime-gpu" in str(exc.value)


@pytest.mark.skipif("CUDAExecutionProvider" in ort.get_available_providers(), reason="a GPU build")
def test_a_gpu_provider_that_does_not_start_is_refused_not_swapped_for_the_cpu(tiny_model_dir, monkeypatch):
    # As a GPU wheel on a machine without a driver: the build lists CUDA, the session falls back to
    # the CPU. Only the availability list is patched; onnxruntime's own fallback is real.
    available = ort.get_available_providers()
    monkeypatch.setattr(ort, "get_available_providers", lambda: ["CUDAExecutionProvider", *available])
    with pytest.raises(ProviderUnavailable, match="did not start"):
        ort_session(tiny_model_dir / "planner.onnx", 1, "cuda")


def test_an_unknown_provider_is_a_value_error(tiny_model_dir):
    with pytest.raises(ValueError, match="unknown execution provider 'gpu'"):
        ort_session(tiny_model_dir / "planner.onnx", 1, "gpu")
