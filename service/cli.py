"""`vxp serve`: run the retrieval service over an artifact folder and a store folder.

Command-line options override the VXP_* environment variables (service/settings.py), which set the rest
(admin and read tokens, limits, threads).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import socket
import sys
from collections.abc import Mapping
from pathlib import Path

from service.encoders import check_artifacts, choose_image_encoder
from service.errors import ConfigError
from service.settings import ENV_PREFIX, Settings
from service.store import Store

STARTUP_FAILURE = 3  # uvicorn's exit status for an app that did not start (its lifespan failed)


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
    parser.add_argument("--image-encoder", metavar="NAME",
                        help="fp32, a faster variant the artifact folder ships (its manifest lists them), or auto: the"
                        " shipped variant measured fastest at export, else fp32 (or VXP_IMAGE_ENCODER; default auto)")
    parser.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"],
                        help="level of the service's log and uvicorn's (default info)")
    # uvicorn's own choices; auto takes httptools and uvloop, which install with the service
    parser.add_argument("--http", default="auto", choices=["auto", "h11", "httptools"],
                        help="HTTP parser (default auto: httptools; the pure-Python h11); both refuse request headers"
                        " beyond VXP_MAX_HEADER_BYTES")
    parser.add_argument("--loop", default="auto", choices=["auto", "asyncio", "uvloop"],
                        help="event loop (default auto: uvloop, else asyncio's)")
    parser.add_argument("--openapi", type=Path, metavar="FILE",
                        help="write the OpenAPI spec (JSON) to FILE and exit, for client generators;"
                        " needs no artifacts")


# The settings that have a command-line option; the others come from VXP_* environment variables only.
OPTIONS = ("artifacts", "store", "seed_archive", "seed_map", "seed_modality", "image_encoder")


def build_settings(options: Mapping[str, object], environ: Mapping[str, str] | None = None) -> Settings:
    """The settings of the VXP_* environment variables (os.environ unless given), where each of OPTIONS given in
    `options` (not None) takes the place of its variable. A bad value raises ConfigError naming the variable."""
    environ = os.environ if environ is None else environ
    given = {ENV_PREFIX + name.upper(): str(options[name]) for name in OPTIONS if options.get(name) is not None}
    return Settings.from_env({**environ, **given})


def run(args: argparse.Namespace) -> int:
    if args.openapi is not None:
        return write_openapi(args.openapi)
    try:
        settings = build_settings(vars(args))
    except ConfigError as err:
        return fail(str(err))
    return serve(settings, args)


def serve(settings: Settings, args: argparse.Namespace, listener: socket.socket | None = None) -> int:
    """Take the port args.host, args.port (unless the caller took it: `listener`) and check the settings' folders,
    then run the service with them there. The common mistakes are one line and exit status 2 here, before the model
    loads, not a trace from the lifespan."""
    # FastAPI, FAISS and uvicorn take most of a second to import: not for `vxp serve --help` or an argument error
    import uvicorn

    from service.main import create_app
    from service.server import http_protocol, log_config

    try:
        listener = listener or listen(args.host, args.port)
    except ConfigError as err:
        return fail(str(err))
    with listener:
        # The log is configured here (uvicorn.Config does it), so that the checks' own lines are printed too.
        config = uvicorn.Config(create_app(settings), host=args.host, port=args.port, log_level=args.log_level,
                                log_config=log_config(args.log_level), http=http_protocol(args.http), loop=args.loop,
                                h11_max_incomplete_event_size=settings.max_header_bytes)
        try:
            manifest = check_artifacts(settings.artifacts)
            image_encoder, image_file = choose_image_encoder(settings.artifacts, manifest, settings.image_encoder)
            if settings.seed_archive is not None and not settings.seed_archive.is_file():
                raise ConfigError(f"the seed archive {settings.seed_archive} does not exist")
            Store(settings.store).close()  # a store in use, unreadable or too new as one line here; the app reopens it
        except ConfigError as err:
            return fail(str(err))
        except OSError as err:
            return fail(f"cannot use the store {settings.store}: {err.strerror}")
        print(f"vxp serve: image encoder {image_encoder} ({image_file})", file=sys.stderr)
        if not settings.admin_token:
            print("vxp serve: no admin token (VXP_ADMIN_TOKEN): the service is read-only", file=sys.stderr)
        host, port = listener.getsockname()[:2]
        print(f"vxp serve: listening on http://{f'[{host}]' if ':' in host else host}:{port}", file=sys.stderr)
        server = uvicorn.Server(config)
        with contextlib.suppress(KeyboardInterrupt):  # as uvicorn.run: Ctrl+C before its signal handlers are in place
            server.run(sockets=[listener])
    return 0 if server.started else STARTUP_FAILURE


def listen(host: str, port: int) -> socket.socket:
    """A listening TCP socket on (host, port), bound as uvicorn binds its own (SO_REUSEADDR; IPv6 when the host
    has a colon), and handed to it: a port in use shows before the model loads. A ConfigError names the address."""
    listener = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
    try:
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind((host, port))
        listener.listen()
    except (OSError, OverflowError) as err:  # OverflowError: a port beyond 65535
        listener.close()
        raise ConfigError(f"cannot listen on {host}:{port}: {getattr(err, 'strerror', None) or err}") from err
    except BaseException:
        listener.close()
        raise
    return listener


def fail(message: str) -> int:
    """A refused start: one line on stderr and exit status 2."""
    print(f"vxp serve: error: {message}", file=sys.stderr)
    return 2


def openapi_spec() -> dict:
    """The app's OpenAPI document; the routes do not depend on the settings, so none are needed."""
    from service.main import create_app  # FastAPI and FAISS: imported only when the spec is asked for (see serve)

    return create_app(Settings(artifacts=Path("."), store=Path("."))).openapi()


def write_openapi(path: Path) -> int:
    try:
        path.write_text(json.dumps(openapi_spec(), indent=2, sort_keys=True) + "\n", encoding="utf-8")
    except OSError as err:
        return fail(f"cannot write {path}: {err.strerror}")
    print(f"wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m service", description="Run the VXP retrieval service.")
    add_arguments(parser)
    return run(parser.parse_args(argv))
