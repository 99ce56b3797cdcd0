import subprocess
import sys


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
