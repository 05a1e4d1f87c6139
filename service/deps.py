"""FastAPI dependencies: the service state, admin and read authorisation, bounded upload reading.

The dependencies are `async def` although none of them waits: FastAPI runs a plain `def` dependency in its thread
pool, one thread hand-off per dependency per request (benchmarks/service-load.md).
"""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Request, UploadFile
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.errors import Forbidden, NotReady, TooLarge, Unauthorized
from service.jobs import JobRunner
from service.retrieval import Retrieval
from service.settings import ADMIN_TOKEN_ENV, Settings

bearer = HTTPBearer(auto_error=False, description="`Authorization: Bearer <token>`: the admin token for writes; for"
                    " reads, the read or the admin token when a read token (VXP_READ_TOKEN) is configured.")
Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]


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


def _matches(given: str, token: str | None) -> bool:
    return token is not None and hmac.compare_digest(given.encode(), token.encode())


async def require_admin(request: Request, credentials: Credentials) -> None:
    """Every write: the bearer token must be the admin token (compared in constant time)."""
    settings: Settings = request.app.state.settings
    if not settings.admin_token:
        raise Forbidden(f"writes are disabled: no admin token is configured; set {ADMIN_TOKEN_ENV} and restart")
    if credentials is None:
        raise Unauthorized("this is an admin operation: send 'Authorization: Bearer <admin token>'")
    if not _matches(credentials.credentials, settings.admin_token):
        raise Forbidden("the bearer token is not the admin token")


async def require_reader(request: Request, credentials: Credentials) -> None:
    """Reads and queries: free unless VXP_READ_TOKEN is set; then the read or the admin token is needed."""
    settings: Settings = request.app.state.settings
    if not settings.read_token:
        return
    if credentials is None:
        raise Unauthorized("queries need a token: send 'Authorization: Bearer <read token>'")
    given = credentials.credentials
    if not (_matches(given, settings.read_token) or _matches(given, settings.admin_token)):
        raise Forbidden("the bearer token is neither the read token nor the admin token")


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
