"""FastAPI dependencies: the service state, admin and read authorisation, bounded upload reading."""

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


def settings(request: Request) -> Settings:
    return request.app.state.settings


def retrieval(request: Request) -> Retrieval:
    service: Retrieval | None = getattr(request.app.state, "retrieval", None)
    if service is None or not service.ready.is_set():
        raise NotReady("the service is loading its indexes; retry in a moment (GET /v1/ready)")
    return service


def jobs(request: Request) -> JobRunner:
    retrieval(request)
    return request.app.state.jobs


def _matches(given: str, token: str | None) -> bool:
    return token is not None and hmac.compare_digest(given.encode(), token.encode())


def require_admin(request: Request, credentials: Credentials) -> None:
    """Every write: the bearer token must be the admin token (compared in constant time)."""
    config = settings(request)
    if not config.admin_token:
        raise Forbidden(f"writes are disabled: no admin token is configured; set {ADMIN_TOKEN_ENV} and restart")
    if credentials is None:
        raise Unauthorized("this is an admin operation: send 'Authorization: Bearer <admin token>'")
    if not _matches(credentials.credentials, config.admin_token):
        raise Forbidden("the bearer token is not the admin token")


def require_reader(request: Request, credentials: Credentials) -> None:
    """Reads and queries: free unless VXP_READ_TOKEN is set; then the read or the admin token is needed."""
    config = settings(request)
    if not config.read_token:
        return
    if credentials is None:
        raise Unauthorized("queries need a token: send 'Authorization: Bearer <read token>'")
    given = credentials.credentials
    if not (_matches(given, config.read_token) or _matches(given, config.admin_token)):
        raise Forbidden("the bearer token is neither the read token nor the admin token")


def read_upload(upload: UploadFile, limit: int) -> bytes:
    """The uploaded file's bytes, refused above `limit` (the body limit also applies before parsing)."""
    data = upload.file.read(limit + 1)
    if len(data) > limit:
        raise TooLarge(f"{upload.filename or 'the file'} is larger than {limit} bytes (VXP_MAX_BODY_BYTES)")
    return data


ServiceDep = Annotated[Retrieval, Depends(retrieval)]
JobsDep = Annotated[JobRunner, Depends(jobs)]
SettingsDep = Annotated[Settings, Depends(settings)]
Admin = [Depends(require_admin)]
Reader = [Depends(require_reader)]
