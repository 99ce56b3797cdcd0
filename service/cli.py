"""`vadv2-serve`: serve a model directory over HTTP (uvicorn)."""

from __future__ import annotations

import argparse
import sys

from pydantic import ValidationError

from .logs import configure
from .settings import Settings


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="vadv2-serve",
        description="Serve VADv2 behind POST /plan. Every option also reads from VADV2_<NAME> (e.g. VADV2_PORT).",
    )
    fields = Settings.model_fields
    for name, info in fields.items():
        parser.add_argument(
            f"--{name.replace('_', '-')}",
            dest=name,
            default=None,
            help=f"{info.description} (env VADV2_{name.upper()})",
        )
    args = parser.parse_args(argv)
    try:
        settings = Settings(**{k: v for k, v in vars(args).items() if v is not None})
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "settings"
        print(f"vadv2-serve: error: {where}: {first['msg']}", file=sys.stderr)  # noqa: T201
        return 2
    configure(settings.log_level, settings.log_format)
    import uvicorn

    from .app import create_app

    # log_config=None: uvicorn's own loggers go through our handler (JSON lines too).
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_level=settings.log_level,
                timeout_graceful_shutdown=30, log_config=None)  # fmt: skip
    return 0


def app_factory():
    """For `uvicorn --factory vadv2.service.cli:app_factory` (settings from the environment)."""
    from .app import create_app

    return create_app(Settings())


if __name__ == "__main__":
    raise SystemExit(main())
