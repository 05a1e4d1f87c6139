"""HTTP routes, one module per resource; `errors(...)` documents the JSON error responses of a route."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, File, Form, Path, Request, UploadFile
from pydantic import ValidationError

from service.errors import BadInput
from service.retrieval import Sensing
from service.schemas import LAYOUT_DOC, NAME_PATTERN, Absent, Coordinate, ErrorBody, PointLayout, SensorProfile
from service.settings import Settings
from service.store import MapRecord, Pose, check_pose

MapPath = Annotated[str, Path(pattern=NAME_PATTERN, description="The map's name.", examples=["town-day"])]
# Optional form fields: a form cannot carry null, so an absent value is a field left out (schemas.Absent).
OptionalForm = Annotated[float | Absent, Form(allow_inf_nan=False)]
OptionalCoordinate = Annotated[Coordinate | Absent, Form(allow_inf_nan=False)]  # the bound inside: the spec has it
ARCHIVE_LIMIT = (f"The request may be up to VXP_MAX_ARCHIVE_BYTES ({Settings.max_archive_bytes >> 30} GiB by default),"
                 f" where other uploads may be up to VXP_MAX_BODY_BYTES ({Settings.max_body_bytes >> 20} MiB);"
                 " 413 above.")
# An operation that takes an Archive gets VXP_MAX_ARCHIVE_BYTES as its body limit (service/main.py, BodyLimit).
Archive = Annotated[UploadFile, File(
    description="tar (optionally gzip/bzip2/xz) or zip archive, up to VXP_MAX_ARCHIVE_BYTES.")]

_DESCRIPTIONS = {
    400: "The body cannot be parsed (malformed JSON or multipart form data).",
    401: "No bearer token was sent (writes, and reads when a read token is configured).",
    403: "The bearer token is wrong, or writes are disabled (no admin token configured).",
    404: "The map, place or job does not exist.",
    409: "Conflict: the map exists already, or was filled by another model.",
    413: "Too large: body, points, pixels or archive beyond the configured limits.",
    415: "The file's format is not recognised.",
    422: "The request or the file's content is invalid.",
    503: "The service is still loading its indexes, or its decodes fill their memory budget (Retry-After).",
    507: "Insufficient storage: the store's disk (or the temporary folder an archive is spooled to) is full or cannot"
         " be written; the message names the folder. Free space and retry.",
}


def errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    return {code: {"model": ErrorBody, "description": _DESCRIPTIONS[code]} for code in codes}


def json_errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """errors() of a route whose own answer is not JSON: a model would be listed under the route's media type."""
    body = {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}
    return {code: {"description": _DESCRIPTIONS[code], "content": body} for code in codes}


READ_ERRORS = (401, 403, 404, 422, 503)
BODY_ERROR = 400  # operations that read a body
WRITE_ERRORS = (401, 403, 404, 409, 413, 415, 422, 503, 507)

# Reads are open unless VXP_READ_TOKEN is set. The spec is one document whatever the settings, so it makes the bearer
# token optional on reads: FastAPI lists {"HTTPBearer": []} from the dependency and openapi_extra appends {} to it.
OPTIONAL_AUTH: dict[str, Any] = {"security": [{}]}


@dataclass(frozen=True)
class SensingForm:
    """What a file upload says about how to read and place its file (service/retrieval.py's Sensing)."""

    point_layout: str | None
    profile: dict[str, Any] | None
    origin: Pose | None

    def over(self, record: MapRecord | None) -> Sensing:
        """These settings over the map's."""
        return Sensing.of(record, self.point_layout, self.profile, self.origin)


ORIGIN_DOC = ("For a georeferenced cloud (coordinates in a map frame, e.g. UTM): the LiDAR's {} in that frame;"
              " give all four origin fields to encode it in the sensor frame (service/georef.py).")


async def sensing_form(  # async: no thread hand-off (service/deps.py)
    point_layout: Annotated[PointLayout | Absent, Form(description=LAYOUT_DOC + " Default: the map's.")] = None,
    profile: Annotated[str | Absent, Form(description="A JSON SensorProfile (lidar_to_encoder, camera,"
                                          " virtual_lidar); its parts replace the map's, a part given as null"
                                          " clears the map's for this request.")] = None,
    origin_northing: Annotated[float | Absent,
                               Form(allow_inf_nan=False, description=ORIGIN_DOC.format("northing"))] = None,
    origin_easting: Annotated[float | Absent,
                              Form(allow_inf_nan=False, description=ORIGIN_DOC.format("easting"))] = None,
    origin_height: Annotated[float | Absent,
                             Form(allow_inf_nan=False, description=ORIGIN_DOC.format("height"))] = None,
    origin_yaw: Annotated[float | Absent, Form(
        allow_inf_nan=False,
        description=ORIGIN_DOC.format("heading (radians, counter-clockwise from grid east)"))] = None,
) -> SensingForm:
    return SensingForm(point_layout, _profile(profile),
                       _origin(origin_northing, origin_easting, origin_height, origin_yaw))


SensingFormDep = Annotated[SensingForm, Depends(sensing_form)]


async def no_empty_fields(request: Request) -> None:
    """Refuse a form field sent empty: FastAPI reads `k=""` as k left out (the default), so garbage would pass as
    a choice the client did not make. The form is the one FastAPI has parsed already (Starlette keeps it)."""
    form = await request.form()
    empty = sorted({key for key, value in form.multi_items() if isinstance(value, str) and value == ""})
    if empty:
        raise BadInput(f"form field(s) {', '.join(empty)} are empty: give a value or leave the field out")


FormFields = [Depends(no_empty_fields)]  # the dependencies of every operation that takes form fields


def _profile(text: str | None) -> dict[str, Any] | None:
    if text is None or not text.strip():
        return None
    try:
        profile = SensorProfile.model_validate_json(text)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(part) for part in first["loc"])
        raise BadInput(f"profile{'.' + where if where else ''}: {first['msg']}") from None
    # A part given as null stays (None: it clears the map's part for this request); a part left out is absent.
    return {part: value for part, value in profile.model_dump().items() if part in profile.model_fields_set}


def _origin(northing: float | None, easting: float | None, height: float | None, yaw: float | None) -> Pose | None:
    values = {"origin_northing": northing, "origin_easting": easting, "origin_height": height, "origin_yaw": yaw}
    if not given_together(values, "a sensor origin"):
        return None
    return check_pose(Pose(northing, easting, height, yaw), "origin_")  # type: ignore[arg-type]


def given_together(values: dict[str, float | None], what: str) -> bool:
    """Whether form fields that only mean something together are given: all (True) or none (False); some of them
    is a BadInput naming the missing ones."""
    missing = [name for name, value in values.items() if value is None]
    if len(missing) == len(values):
        return False
    if missing:
        count = {3: "all three", 4: "all four"}.get(len(values), "all")
        raise BadInput(f"{what} needs {count} of {list(values)}; missing {missing}")
    return True
