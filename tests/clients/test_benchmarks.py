"""The serving benchmark's own pieces that a run would only reach minutes in."""

import importlib.util
from pathlib import Path

SERVING = Path(__file__).resolve().parents[2] / "clients" / "benchmarks" / "serving.py"


def test_the_litserve_peer_app_is_valid_python():
    """The LitServe peer is a script kept as a string and written out at run time; an edit that
    broke it (an import pasted in at column 0) only showed when the peer failed to start."""
    spec = importlib.util.spec_from_file_location("serving_benchmark", SERVING)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    compile(module.LITSERVE_APP, "litserve_app.py", "exec")
