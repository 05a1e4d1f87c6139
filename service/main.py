"""Builds the FastAPI app: routes, error handlers, authentication, body-size and metrics middleware, and the
lifespan that loads the encoders, the record and the indexes.

Run it with `vxp serve --artifacts DIR --store DIR` or `uvicorn --factory service.main:create_app` (settings from
VXP_* environment variables, see service/settings.py).
"""

from __future__ import annotations

import logging
import sqlite3
import tempfile
import threading
import time
from collections.abc import AsyncIterator, Sequence
from contextlib import asynccontextmanager
from pathlib import Path
from typing import get_type_hints

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from starlette.exceptions import HTTPException
from starlette.formparsers import MultiPartParser
from starlette.routing import BaseRoute, Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service import memory, metrics, timing
from service.auth import Authenticate, may_read, scope_credentials
from service.errors import InsufficientStorage, ServiceError, TooLarge, storage_fault
from service.jobs import JobRunner
from service.retrieval import Retrieval
from service.routes import Archive, jobs, maps, places, query, system
from service.settings import Settings

log = logging.getLogger("vxp.service")

DESCRIPTION = """Camera-LiDAR place recognition (VXP): geo-tagged maps of images or LiDAR scans in FAISS indexes.
Query a map with an image or a point cloud (the modality is detected from the file) and get the nearest places.
Writes need `Authorization: Bearer <admin token>`; reads and queries are open, or need the read token (or the admin
token) when one is configured."""


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings: Settings = app.state.settings
    retrieval = Retrieval(settings)  # loads and checks the encoders: a bad artifact folder stops the start here
    runner = JobRunner(retrieval)
    app.state.retrieval, app.state.jobs = retrieval, runner
    stop = threading.Event()

    def load() -> None:
        try:
            retrieval.load_indexes()
            runner.start()
            if settings.seed_archive is not None:
                seed(retrieval, runner, settings)
        except Exception:  # the process stays up (health answers) but never reports ready; the log says why
            log.exception("loading the indexes failed; the service will not become ready")
            return
        retrieval.ready.set()  # /v1/ready answered 503 until now

    def save_periodically() -> None:
        while not stop.wait(settings.index_save_seconds):
            retrieval.save_indexes()

    threads = [threading.Thread(target=load, name="vxp-load", daemon=True),
               threading.Thread(target=save_periodically, name="vxp-save", daemon=True)]
    for thread in threads:
        thread.start()
    try:
        yield
    finally:
        stop.set()
        runner.stop()
        for thread in threads:
            thread.join(timeout=60)
        retrieval.close()


def seed(retrieval: Retrieval, runner: JobRunner, settings: Settings) -> None:
    """Fill the seed map from the seed archive on the first start (or a later one that finds it empty and idle)."""
    assert settings.seed_archive is not None
    record = next((m for m in retrieval.store.list_maps() if m.name == settings.seed_map), None)
    if record is not None and (record.size or any(j.map_id == record.id for j in retrieval.store.unfinished_jobs())):
        return
    try:
        if record is None:
            record = retrieval.create_map(settings.seed_map, settings.seed_modality, "exact")
        with open(settings.seed_archive, "rb") as archive:
            job = runner.submit(record, archive)
    except ServiceError as err:
        log.error("the seed archive %s was refused: %s", settings.seed_archive, err.message)
        return
    log.warning("filling map %r from %s: job %s, %d places", record.name, settings.seed_archive, job.id, job.total)


def takes_archive(route: BaseRoute) -> bool:
    """Whether the route's operation takes an archive upload (a parameter of type service.routes.Archive)."""
    return isinstance(route, APIRoute) and Archive in get_type_hints(route.endpoint, include_extras=True).values()


class BodyLimit:
    """Refuse bodies over the limit with 413, by Content-Length up front or by counting a streamed body: the archive
    limit on the routes that take an archive, the body limit on every other path."""

    def __init__(self, app: ASGIApp, settings: Settings, archive_routes: Sequence[BaseRoute]) -> None:
        self.app, self.settings, self.archive_routes = app, settings, archive_routes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        # Before routing: the path decides (any method; a wrong one is answered 405 without reading the body).
        archive = any(route.matches(scope)[0] is not Match.NONE for route in self.archive_routes)
        limit = self.settings.max_archive_bytes if archive else self.settings.max_body_bytes
        env = "VXP_MAX_ARCHIVE_BYTES" if archive else "VXP_MAX_BODY_BYTES"
        message = f"the request body is larger than {limit} bytes ({env})"
        headers = dict(scope["headers"])
        length = headers.get(b"content-length")
        if length is not None and length.isdigit() and int(length) > limit:
            await JSONResponse({"error": message}, status_code=413)(scope, receive, send)
            return
        received = 0

        async def counted() -> Message:
            nonlocal received
            event = await receive()
            received += len(event.get("body", b""))
            if received > limit:
                raise TooLarge(message)
            return event

        await self.app(scope, counted, send)


class Metrics:
    """Count requests and time them, labelled by the route's path template (not the raw path); every response gets
    its Server-Timing header (service/timing.py), but where a read token is set only a client that may read gets it
    (the breakdown tells how the service spends its time)."""

    def __init__(self, app: ASGIApp, settings: Settings) -> None:
        self.app, self.settings = app, settings

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500
        timed = not self.settings.read_token or may_read(self.settings, await scope_credentials(scope))

        with timing.request() as record:

            async def recorded(event: Message) -> None:
                nonlocal status
                if event["type"] == "http.response.start":
                    status = event["status"]
                    if timed:
                        value = timing.header_value(record, start, time.perf_counter())
                        event = {**event, "headers": [*event.get("headers", []), (b"server-timing", value.encode())]}
                await send(event)

            try:
                await self.app(scope, receive, recorded)
            finally:
                route = scope.get("route")
                path = getattr(route, "path", "unmatched")
                metrics.REQUESTS.inc(method=scope["method"], route=path, status=str(status))
                metrics.LATENCY.observe(time.perf_counter() - start, method=scope["method"], route=path)


def _validation_message(err: RequestValidationError) -> str:
    parts = []
    for problem in err.errors()[:5]:
        where = ".".join(str(p) for p in problem.get("loc", ()) if p not in ("body",)) or "request"
        parts.append(f"{where}: {problem.get('msg', 'invalid')}")
    return "invalid request: " + "; ".join(parts)


def _allow_header(request: Request, err: HTTPException) -> dict[str, str] | None:
    """The Allow header of a 405: every method the spec lists for the path. Starlette names only the methods of the
    first route that matched the path (POST for /v1/maps, which also has GET)."""
    route = request.scope.get("route")
    operations = request.app.openapi()["paths"].get(getattr(route, "path_format", None))
    if not operations:
        return err.headers
    return {"Allow": ", ".join(sorted(method.upper() for method in operations))}


def install_error_handlers(app: FastAPI) -> None:
    """Every error is JSON `{"error": "..."}`; bad input never becomes a 500."""

    @app.exception_handler(ServiceError)
    async def service_error(_: Request, err: ServiceError) -> JSONResponse:
        return JSONResponse({"error": err.message}, status_code=err.status, headers=err.headers or None)

    @app.exception_handler(RequestValidationError)
    async def validation_error(_: Request, err: RequestValidationError) -> JSONResponse:
        detail = [{"loc": [str(p) for p in e.get("loc", ())], "msg": str(e.get("msg", "")),
                   "type": str(e.get("type", ""))} for e in err.errors()]
        return JSONResponse({"error": _validation_message(err), "detail": detail}, status_code=422)

    @app.exception_handler(HTTPException)
    async def http_error(request: Request, err: HTTPException) -> JSONResponse:
        if isinstance(err.__cause__, ServiceError):  # FastAPI wraps errors raised while reading the body
            return await service_error(request, err.__cause__)
        if storage_fault(err.__cause__):  # spooling a large upload to the temporary folder failed
            folder = Path(tempfile.gettempdir())
            return await service_error(request, InsufficientStorage.of(err.__cause__, folder, "the temporary folder"
                                                                       " (uploads beyond VXP_MAX_BODY_BYTES are"
                                                                       " spooled there; TMPDIR sets it)"))
        headers = _allow_header(request, err) if err.status_code == 405 else err.headers
        return JSONResponse({"error": str(err.detail)}, status_code=err.status_code, headers=headers)

    # Storage errors are 507: a full disk is the operator's to fix, not a bug (and not a reset connection).
    @app.exception_handler(OSError)
    @app.exception_handler(sqlite3.Error)
    async def storage_error(request: Request, err: Exception) -> JSONResponse:
        if not storage_fault(err):
            return await internal_error(request, err)
        log.error("%s %s: %s", request.method, request.url.path, err)
        return await service_error(request, InsufficientStorage.of(err, request.app.state.settings.store))

    @app.exception_handler(Exception)
    async def internal_error(request: Request, err: Exception) -> JSONResponse:
        log.exception("internal error on %s %s", request.method, request.url.path)
        return JSONResponse({"error": "internal error; see the server log"}, status_code=500)


def create_app(settings: Settings | None = None) -> FastAPI:
    """The app; settings default to the VXP_* environment variables."""
    settings = settings or Settings.from_env()
    # Starlette writes an uploaded file past 1 MB to a temporary file; a query's or a place's file is read into memory
    # whole anyway, so it stays there up to the body limit (a 1.9 MB KITTI scan parsed in 0.8 instead of 4.4 ms:
    # benchmarks/service-load.md). An archive larger than that still spools to disk. The setting is Starlette's,
    # for the whole process.
    MultiPartParser.spool_max_size = settings.max_body_bytes
    # glibc's malloc otherwise gives each request thread an arena of its own, each keeping its high-water mark: the
    # RSS under load climbed for as long as the load lasted (service/memory.py). Before the request threads start.
    memory.limit_arenas()
    # operationId = the route's function name (create_map, query_file, ...): generated clients get those names.
    app = FastAPI(title="VXP place recognition service", version="1", description=DESCRIPTION, lifespan=lifespan,
                  generate_unique_id_function=lambda route: route.name)
    app.state.settings = settings
    routes: list[BaseRoute] = []
    for module in (system, maps, places, query, jobs):
        app.include_router(module.router)  # each router's routes carry its prefix, the app adds none
        routes += module.router.routes
    install_error_handlers(app)
    app.add_middleware(BodyLimit, settings=settings, archive_routes=[r for r in routes if takes_archive(r)])
    app.add_middleware(Authenticate, settings=settings, routes=routes)  # runs before BodyLimit
    app.add_middleware(Metrics, settings=settings)
    return app
