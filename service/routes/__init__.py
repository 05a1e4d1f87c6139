"""HTTP routes, one module per resource; `errors(...)` documents the JSON error responses of a route."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Form, Path
from pydantic.json_schema import SkipJsonSchema

from service.schemas import NAME_PATTERN, ErrorBody

MapPath = Annotated[str, Path(pattern=NAME_PATTERN, description="The map's name.", examples=["town-day"])]
# Optional form fields: a form cannot carry null, so an absent value is a field left out. The spec says "number" (or
# "string"), not "or null"; None is only the Python default, kept out of the schema.
Absent = SkipJsonSchema[None]
OptionalForm = Annotated[float | Absent, Form(allow_inf_nan=False)]

_DESCRIPTIONS = {
    400: "The body cannot be parsed (malformed JSON or multipart form data).",
    401: "No bearer token was sent (writes, and reads when a read token is configured).",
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
BODY_ERROR = 400  # operations that read a body
WRITE_ERRORS = (401, 403, 404, 409, 413, 415, 422, 503)

# Reads are open unless VXP_READ_TOKEN is set. The spec is one document whatever the settings, so it makes the bearer
# token optional on reads: FastAPI lists {"HTTPBearer": []} from the dependency and openapi_extra appends {} to it.
OPTIONAL_AUTH: dict[str, Any] = {"security": [{}]}
