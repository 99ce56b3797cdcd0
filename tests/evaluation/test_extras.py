"""The commands that need an extra say so in one line, as the console scripts start them, in an
install without it (torch, highway-env, onnx hidden in a subprocess)."""

import subprocess
import sys
from pathlib import Path

import pytest
import tomllib

ROOT = Path(__file__).resolve().parents[2]
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
# What the runtime-only install lacks. None in sys.modules reads as not installed (find_spec gives
# None, import raises ImportError), so the subprocess sees the install the quick start builds.
HIDDEN = ["torch", "scipy", "tqdm", "highway_env", "gymnasium", "matplotlib", "onnx", "onnxscript"]
RUN_WITHOUT_EXTRAS = """
import importlib, sys
for name in {hidden!r}:
    sys.modules[name] = None
module, function = {entry!r}.split(":")
sys.argv = [{prog!r}, "--help"]
sys.exit(getattr(importlib.import_module(module), function)())
"""
NEEDS = {"vadv2-data": "train", "vadv2-train": "train", "vadv2-eval": "train", "vadv2-export": "export"}


@pytest.mark.parametrize("prog", sorted(NEEDS))
def test_a_command_without_its_extra_prints_one_line_and_exits_2(prog):
    code = RUN_WITHOUT_EXTRAS.format(hidden=HIDDEN, entry=SCRIPTS[prog], prog=prog)
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stderr
    assert result.stdout == ""
    extra = NEEDS[prog]
    assert result.stderr.startswith(f"{prog}: error: this command needs the {extra} extra (")
    assert result.stderr.endswith(f'pip install -e ".[{extra}]"\n') and result.stderr.count("\n") == 1


def test_vadv2_vocab_needs_no_extra():
    code = RUN_WITHOUT_EXTRAS.format(hidden=HIDDEN, entry=SCRIPTS["vadv2-vocab"], prog="vadv2-vocab")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and result.stdout.startswith("usage: vadv2-vocab"), result.stderr
