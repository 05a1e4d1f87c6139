"""Bearer-token authorisation: the admin token for writes, the read token (where one is set) for reads.

One check per kind of access, called by the routes' dependencies (which put the bearer scheme in the OpenAPI spec)
and, before anything else, by the Authenticate middleware: it finds the route a request will reach and refuses it
before a byte of the body is read (FastAPI reads and parses a body, spooling a multipart upload to disk, before it
runs a route's dependencies).
"""

from __future__ import annotations

import hmac
from collections.abc import Callable, Sequence
from typing import Annotated

from fastapi import Depends, Request
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.routing import BaseRoute, Match
from starlette.types import ASGIApp, Receive, Scope, Send

from service.errors import Forbidden, ServiceError, Unauthorized
from service.settings import ADMIN_TOKEN_ENV, Settings

bearer = HTTPBearer(auto_error=False, description="`Authorization: Bearer <token>`: the admin token for writes; for"
                    " reads, the read or the admin token when a read token (VXP_READ_TOKEN) is configured.")
Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]
Check = Callable[[Settings, HTTPAuthorizationCredentials | None], None]


def _matches(given: str, token: str | None) -> bool:
    return token is not None and hmac.compare_digest(given.encode(), token.encode())


def check_admin(settings: Settings, credentials: HTTPAuthorizationCredentials | None) -> None:
    """Every write: the bearer token must be the admin token (compared in constant time)."""
    if not settings.admin_token:
        raise Forbidden(f"writes are disabled: no admin token is configured; set {ADMIN_TOKEN_ENV} and restart")
    if credentials is None:
        raise Unauthorized("this is an admin operation: send 'Authorization: Bearer <admin token>'")
    if not _matches(credentials.credentials, settings.admin_token):
        raise Forbidden("the bearer token is not the admin token")


def check_reader(settings: Settings, credentials: HTTPAuthorizationCredentials | None) -> None:
    """Reads and queries: free unless VXP_READ_TOKEN is set; then the read or the admin token is needed."""
    if not settings.read_token:
        return
    if credentials is None:
        raise Unauthorized("queries need a token: send 'Authorization: Bearer <read token>'")
    given = credentials.credentials
    if not (_matches(given, settings.read_token) or _matches(given, settings.admin_token)):
        raise Forbidden("the bearer token is neither the read token nor the admin token")


def may_read(settings: Settings, credentials: HTTPAuthorizationCredentials | None) -> bool:
    """Whether check_reader lets these credentials through (for answers that only leave details out)."""
    try:
        check_reader(settings, credentials)
    except ServiceError:
        return False
    return True


async def require_admin(request: Request, credentials: Credentials) -> None:
    check_admin(request.app.state.settings, credentials)


async def require_reader(request: Request, credentials: Credentials) -> None:
    check_reader(request.app.state.settings, credentials)


CHECKS: dict[Callable, Check] = {require_admin: check_admin, require_reader: check_reader}


def route_check(route: BaseRoute) -> Check | None:
    """The check of a route whose dependencies require a token (require_admin or require_reader), else None."""
    if not isinstance(route, APIRoute):
        return None
    return next((CHECKS[d.dependency] for d in route.dependencies if d.dependency in CHECKS), None)


async def scope_credentials(scope: Scope) -> HTTPAuthorizationCredentials | None:
    """The request's bearer credentials, read from its headers as the dependencies read them."""
    return await bearer(Request(scope))


class Authenticate:
    """Run the token check of the route a request matches (Starlette's rule: the first route that matches path and
    method) before the app sees the request, so a refused request's body is never received."""

    def __init__(self, app: ASGIApp, settings: Settings, routes: Sequence[BaseRoute]) -> None:
        self.app, self.settings, self.routes = app, settings, routes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            route = next((r for r in self.routes if r.matches(scope)[0] is Match.FULL), None)
            check = route_check(route) if route is not None else None
            if check is not None:
                try:
                    check(self.settings, await scope_credentials(scope))
                except ServiceError as err:
                    scope["route"] = route  # the metrics label it by its route, as the router would
                    await JSONResponse({"error": err.message}, status_code=err.status)(scope, receive, send)
                    return
        await self.app(scope, receive, send)
