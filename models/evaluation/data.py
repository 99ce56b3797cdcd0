"""`vadv2-data`: the demonstrations of `vadv2.models.data.generate`, plus the recovery drivers
that need a planner in the closed loop (so the command sits here, above the model package):

    expert  IDM + MOBIL drives; each sample is labelled by what it then drove (demonstrations)
    vadv2   the learned planner of --planner-dir drives (DAgger); the oracle labels each state
    dart    the oracle drives with perturbations (DART); the oracle labels each state
"""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path

from vadv2.models.data import generate

from .dagger import collect_for_data


def _recovery(driver: str):
    def make(args: argparse.Namespace) -> generate.Driving:
        planner_dir, tolerance = None, 0.0
        if driver == "vadv2":
            from vadv2.contract.config import VADv2Config, tiny_config
            from vadv2.service.engine import ModelDirError, load_manifest
            from vadv2.service.settings import default_model_dir

            planner_dir = str(args.planner_dir or default_model_dir())
            # ModelDirError here, not from every worker; a sensor of another size too.
            manifest = load_manifest(Path(planner_dir)).manifest
            served = manifest.config
            # DAgger visits the states the planner visits as it is served: with its post-solver.
            tolerance = manifest.post_solver.refine_tolerance
            config = tiny_config() if args.tiny else VADv2Config()
            sensor = ("image_history", "image_height", "image_width")
            if [getattr(served, k) for k in sensor] != [getattr(config, k) for k in sensor]:
                raise ModelDirError(
                    f"{planner_dir} sees {served.image_history} x {served.image_height}x{served.image_width} frames, "
                    f"this data is {config.image_history} x {config.image_height}x{config.image_width}"
                    f"{' (--tiny)' if args.tiny else ''}: export a model of the same sensor"
                )
        return generate.Driving(
            functools.partial(collect_for_data, driver, planner_dir, tolerance), planner_dir, tolerance
        )

    return make


DRIVERS = {"expert": generate.expert_driver, "vadv2": _recovery("vadv2"), "dart": _recovery("dart")}


def main(argv: list[str] | None = None) -> int:
    from vadv2.service.engine import ModelDirError

    try:
        return generate.main(argv, DRIVERS)
    except ModelDirError as exc:
        print(f"vadv2-data: error: --planner-dir: {exc}", file=sys.stderr)  # noqa: T201
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
