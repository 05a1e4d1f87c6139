"""`vxp serve`: run the retrieval service over an artifact folder and a store folder.

Command-line options override the VXP_* environment variables (service/settings.py), which set the rest
(admin and read tokens, limits, threads).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from service.errors import ConfigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--artifacts", type=Path, help="artifact folder written by `vxp export` (or VXP_ARTIFACTS)")
    parser.add_argument("--store", type=Path, help="folder for the maps' record and indexes (or VXP_STORE)")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8000, help="port to listen on (default 8000)")
    parser.add_argument("--seed-archive", type=Path,
                        help="bulk archive (places.csv + files) that fills --seed-map on the first start")
    parser.add_argument("--seed-map", default="demo", help="name of the map the seed archive fills (default demo)")
    parser.add_argument("--seed-modality", default="cloud", choices=["image", "cloud"],
                        help="what the seed map holds (default cloud: query it with camera images, 2D-3D)")
    parser.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"])
    parser.add_argument("--openapi", type=Path, metavar="FILE",
                        help="write the OpenAPI spec (JSON) to FILE and exit, for client generators; needs no artifacts")


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from service.encoders import check_artifacts
    from service.main import create_app
    from service.settings import Settings
    from service.store import StoreLock

    if args.openapi is not None:
        return write_openapi(args.openapi)

    for name in ("artifacts", "store", "seed_archive", "seed_map", "seed_modality"):
        if getattr(args, name) is not None:
            os.environ[f"VXP_{name.upper()}"] = str(getattr(args, name))
    try:
        settings = Settings.from_env()
        check_artifacts(settings.artifacts)  # the common mistakes as one line here, not a trace from the lifespan
        if settings.seed_archive is not None and not settings.seed_archive.is_file():
            raise ConfigError(f"the seed archive {settings.seed_archive} does not exist")
        StoreLock(settings.store).release()  # a store in use as one line here; the service takes it for good
    except ConfigError as err:
        print(f"vxp serve: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"vxp serve: error: cannot use the store {settings.store}: {err.strerror}", file=sys.stderr)
        return 2
    if not settings.admin_token:
        print("vxp serve: no admin token (VXP_ADMIN_TOKEN): the service is read-only", file=sys.stderr)
    uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level=args.log_level)
    return 0


def openapi_spec() -> dict:
    """The app's OpenAPI document; the routes do not depend on the settings, so none are needed."""
    from service.main import create_app
    from service.settings import Settings

    return create_app(Settings(artifacts=Path("."), store=Path("."))).openapi()


def write_openapi(path: Path) -> int:
    import json

    try:
        path.write_text(json.dumps(openapi_spec(), indent=2, sort_keys=True) + "\n", encoding="utf-8")
    except OSError as err:
        print(f"vxp serve: error: cannot write {path}: {err.strerror}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m service", description="Run the VXP retrieval service.")
    add_arguments(parser)
    return run(parser.parse_args(argv))
