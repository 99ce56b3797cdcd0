import subprocess
import sys

import pytest


def test_service_imports_without_torch():
    code = "import sys, vadv2.service.app, vadv2.service.cli; print('torch' in sys.modules)"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.strip()
    assert out == "False"


def test_runtime_dependencies_exclude_torch():
    import importlib.metadata as md

    base = [r for r in md.requires("vadv2-serve") if "extra ==" not in r]
    assert base and not any(r.lower().startswith("torch") for r in base)
    assert any(r.startswith("torch==2.13.0") for r in md.requires("vadv2-serve") if 'extra == "train"' in r)


def _with_int8_figures(model_dir, tmp_path, **figures):
    """A copy of the export whose recorded parity figures of both quantised variants (int8,
    int8_rerank) are replaced (the gate reads them)."""
    import json
    import shutil

    model = tmp_path / "model"
    shutil.copytree(model_dir, model)
    manifest = json.loads((model / "manifest.json").read_text())
    for variant in ("planner_int8", "planner_int8_rerank"):
        manifest["parity"][variant].update(figures)
    (model / "manifest.json").write_text(json.dumps(manifest))
    return model


def test_a_variant_below_its_parity_gate_is_refused_and_auto_serves_fp32(tiny_model_dir, tmp_path):
    import pytest

    from vadv2.service.engine import Engine, ModelDirError

    model = _with_int8_figures(tiny_model_dir, tmp_path, near_tie_agreement=0.9, decision_flips=0.015)
    with pytest.raises(ModelDirError) as err:
        Engine(model, 1, "int8")
    message = str(err.value)
    assert "parity gate" in message and "near_tie_agreement 0.9 (needs >= 0.995)" in message
    assert "decision_flips 0.015" in message and "\n" not in message
    assert Engine(model, 1, "auto").planner_variant == "fp32"
    passing = {"near_tie_agreement": 1.0, "delta_top1_probability_p99": 0.0, "decision_flips": 0.0}
    (tmp_path / "model").rename(tmp_path / "below")
    # The conflict rule's decisions are gated too: the top-1 may hold while the mass moves.
    model = _with_int8_figures(tiny_model_dir, tmp_path, **passing, conflict_decision_flips=0.02)
    with pytest.raises(ModelDirError, match=r"conflict_decision_flips 0.02 \(needs <= 0.005\)"):
        Engine(model, 1, "int8")
    (tmp_path / "model").rename(tmp_path / "conflict")
    # A manifest from before the conflict check has no figure for it: the rest of the gate decides.
    model = _with_int8_figures(tiny_model_dir, tmp_path, **passing, conflict_decision_flips=None)
    assert Engine(model, 1, "auto").planner_variant == "int8"


def test_a_variant_that_passed_its_gate_is_served_by_default(tiny_model_dir, tmp_path):
    from vadv2.service.engine import Engine, ModelDirError

    model = _with_int8_figures(
        tiny_model_dir, tmp_path, near_tie_agreement=1.0, delta_top1_probability_p99=0.001, decision_flips=0.0
    )
    import numpy as np

    int8, fp32 = Engine(model, 1, "auto"), Engine(model, 1, "fp32")
    assert int8.planner_variant == "int8"
    # Batched, dynamic int8's scores would depend on the batch: auto serves fp32, int8 is refused.
    assert Engine(model, 1, "auto", max_batch_size=8).planner_variant == "fp32"
    with pytest.raises(ModelDirError, match="depend on the rest of its batch"):
        Engine(model, 1, "int8", max_batch_size=8)
    feeds = fp32.blank_feeds()
    # A different graph answers: the quantised one's logits are close to fp32's but not equal.
    a, b = int8.run_planner(feeds)["logits"], fp32.run_planner(feeds)["logits"]
    assert not np.array_equal(a, b) and np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.9


def test_int8_rerank_is_gated_like_int8_and_auto_takes_the_fastest_that_passed(tiny_model_dir, tmp_path):
    import json

    from vadv2.service.engine import Engine, ModelDirError

    model = _with_int8_figures(tiny_model_dir, tmp_path)
    manifest = json.loads((model / "manifest.json").read_text())
    manifest["parity"]["planner_int8_rerank"].update(near_tie_agreement=0.9)
    (model / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelDirError, match="int8_rerank planner fails the parity gate"):
        Engine(model, 1, "int8_rerank")
    passing = {"near_tie_agreement": 1.0, "delta_top1_probability_p99": 0.0, "decision_flips": 0.0}
    manifest["parity"]["planner_int8_rerank"].update(passing)
    manifest["parity"]["planner_int8"].update(near_tie_agreement=0.9)  # int8 alone fails
    (model / "manifest.json").write_text(json.dumps(manifest))
    assert Engine(model, 1, "auto").planner_variant == "int8_rerank"
    with pytest.raises(ModelDirError, match="depend on the rest of its batch"):
        Engine(model, 1, "int8_rerank", max_batch_size=4)
    manifest["parity"]["planner_int8"].update(passing)
    (model / "manifest.json").write_text(json.dumps(manifest))
    assert Engine(model, 1, "auto").planner_variant == "int8"  # both passed: the faster one


def test_serve_help_shows_the_defaults(capsys):
    from vadv2.service.cli import main
    from vadv2.service.settings import Settings

    with pytest.raises(SystemExit) as exit_:
        main(["--help"])
    assert exit_.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps the lines
    assert "--port PORT TCP port (default 8000; env VADV2_PORT)" in text
    assert "(default: the model's) (env VADV2_CONFIDENCE_THRESHOLD)" in text
    assert "(default json; env VADV2_LOG_FORMAT)" in text
    assert text.count("(default ") + text.count("(default: ") == len(Settings.model_fields)


@pytest.mark.skipif(
    "CUDAExecutionProvider" in __import__("onnxruntime").get_available_providers(), reason="a GPU build"
)
def test_serving_on_a_provider_this_build_lacks_is_one_line_at_start_up(tiny_model_dir, capsys):
    from vadv2.service.cli import main

    assert main(["--model-dir", str(tiny_model_dir), "--execution-provider", "cuda"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "execution provider cuda" in err and "CUDAExecutionProvider" in err, err


def test_an_unknown_execution_provider_is_refused_by_the_settings(tiny_model_dir, capsys):
    from vadv2.service.cli import main

    assert main(["--model-dir", str(tiny_model_dir), "--execution-provider", "gpu"]) == 2
    assert "execution_provider" in capsys.readouterr().err


def test_a_mistyped_setting_in_the_environment_is_named_not_ignored_silently():
    from vadv2.service.settings import unknown_environment

    environ = {"VADV2_THREDS": "1", "VADV2_MAX_BATCH": "8", "VADV2_PORT": "80", "vadv2_log_level": "x"}
    # The project's own non-setting variables share the environment and are not named.
    environ |= {"VADV2_TEST_PORT": "1", "VADV2_FUZZ_EXAMPLES": "1000", "VADV2_PAYLOAD": "json", "HOME": "/"}
    ignored = "is not a vadv2-serve setting and is ignored"
    assert unknown_environment(environ) == [
        f"environment variable VADV2_MAX_BATCH {ignored} (did you mean VADV2_MAX_BATCH_SIZE?)",
        f"environment variable VADV2_THREDS {ignored} (did you mean VADV2_THREADS?)",
    ]
