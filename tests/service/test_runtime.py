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


def test_serve_help_shows_the_defaults(capsys):
    from vadv2.service.cli import main
    from vadv2.service.settings import Settings

    with pytest.raises(SystemExit) as exit_:
        main(["--help"])
    assert exit_.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps the lines
    assert "--port PORT TCP port (default 8000; env VADV2_PORT)" in text
    assert "(default 0.15; env VADV2_CONFIDENCE_THRESHOLD)" in text
    assert "(default json; env VADV2_LOG_FORMAT)" in text
    assert text.count("(default ") == len(Settings.model_fields)
