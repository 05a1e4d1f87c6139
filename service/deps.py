"""FastAPI dependencies: the service state, admin and read authorisation (service/auth.py), bounded upload reading.

The dependencies are `async def` although none of them waits: FastAPI runs a plain `def` dependency in its thread
pool, one thread hand-off per dependency per request (benchmarks/service-load.md).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request, UploadFile

from service.auth import require_admin, require_reader
from service.errors import NotReady, TooLarge
from service.jobs import JobRunner
from service.retrieval import Retrieval
from service.settings import Settings


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def _ready(request: Request) -> Retrieval:
    retrieval: Retrieval | None = getattr(request.app.state, "retrieval", None)
    if retrieval is None or not retrieval.ready.is_set():
        raise NotReady("the service is loading its indexes; retry in a moment (GET /v1/ready)")
    return retrieval


async def get_retrieval(request: Request) -> Retrieval:
    return _ready(request)


async def get_job_runner(request: Request) -> JobRunner:
    _ready(request)  # the same 503 while the indexes load
    return request.app.state.jobs


def read_upload(upload: UploadFile, limit: int) -> bytes:
    """The uploaded file's bytes, refused above `limit` (the body limit also applies before parsing)."""
    data = upload.file.read(limit + 1)
    if len(data) > limit:
        raise TooLarge(f"{upload.filename or 'the file'} is larger than {limit} bytes (VXP_MAX_BODY_BYTES)")
    return data


RetrievalDep = Annotated[Retrieval, Depends(get_retrieval)]
JobRunnerDep = Annotated[JobRunner, Depends(get_job_runner)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
Admin = [Depends(require_admin)]
Reader = [Depends(require_reader)]
