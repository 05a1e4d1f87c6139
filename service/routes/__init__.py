"""HTTP routes, one module per resource; `errors(...)` documents the JSON error responses of a route."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Path

from service.schemas import NAME_PATTERN, ErrorBody

MapPath = Annotated[str, Path(pattern=NAME_PATTERN, description="The map's name.", examples=["town-day"])]

_DESCRIPTIONS = {
    401: "No bearer token was sent.",
    403: "The bearer token is wrong, or writes are disabled (no admin token configured).",
    404: "The map, place or job does not exist.",
    409: "Conflict: the map exists already, or was filled by another model.",
    413: "Too large: body, points, pixels or archive beyond the configured limits.",
    415: "The file's format is not recognised.",
    422: "The request or the file's content is invalid.",
    503: "The service is still loading its indexes.",
}


def errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    return {code: {"model": ErrorBody, "description": _DESCRIPTIONS[code]} for code in codes}


READ_ERRORS = (401, 403, 404, 422, 503)
WRITE_ERRORS = (401, 403, 404, 409, 413, 415, 422, 503)
