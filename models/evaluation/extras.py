"""Entry points of the commands that need an optional extra (`train`, `export`).

The console scripts point here, not at the commands' own modules: those import torch (or
highway-env, onnx) at the top, so in the runtime-only install a user got a traceback. Here each
command first checks that its extra is installed and otherwise prints one line naming it. This
module imports only the standard library, so it runs in that install. It sits in the top layer
(docs/development.md "Layout and layering") because it starts commands of every package.
"""

from __future__ import annotations

import importlib.util
import sys


def require(prog: str, extra: str, *modules: str) -> None:
    """Exit with status 2 and one line saying which extra to install when a module is missing."""
    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        print(  # noqa: T201
            f"{prog}: error: this command needs the {extra} extra ({', '.join(missing)} not installed): "
            f'pip install -e ".[{extra}]"',
            file=sys.stderr,
        )
        raise SystemExit(2)


def data() -> int:
    require("vadv2-data", "train", "highway_env")
    from .data import main

    return main()


def train() -> int:
    require("vadv2-train", "train", "torch", "scipy", "tqdm")
    from vadv2.models.train import main

    return main()


def evaluate() -> int:
    # highway-env for closed-loop, matplotlib for the pictures: the whole train extra.
    require("vadv2-eval", "train", "torch", "highway_env", "matplotlib")
    from .evaluate import main

    return main()


def export() -> int:
    # The exporter's entry point lives here too, so that one module holds the command-to-extra table.
    require("vadv2-export", "export", "torch", "onnx", "onnxscript")
    from vadv2.exporter.export import main

    return main()
