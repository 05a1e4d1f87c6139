"""HTTP routes, one module per resource; `errors(...)` documents the JSON error responses of a route."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, File, Form, Path, UploadFile
from pydantic import ValidationError
from pydantic.json_schema import SkipJsonSchema

from service.errors import BadInput
from service.retrieval import Sensing
from service.schemas import LAYOUT_DOC, NAME_PATTERN, ErrorBody, PointLayout, SensorProfile
from service.settings import Settings
from service.store import MapRecord, Pose

MapPath = Annotated[str, Path(pattern=NAME_PATTERN, description="The map's name.", examples=["town-day"])]
# Optional form fields: a form cannot carry null, so an absent value is a field left out. The spec says "number" (or
# "string"), not "or null"; None is only the Python default, kept out of the schema.
Absent = SkipJsonSchema[None]
OptionalForm = Annotated[float | Absent, Form(allow_inf_nan=False)]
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
    503: "The service is still loading its indexes.",
    507: "Insufficient storage: the store's disk (or the temporary folder an archive is spooled to) is full or cannot"
         " be written; the message names the folder. Free space and retry.",
}


def errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    return {code: {"model": ErrorBody, "description": _DESCRIPTIONS[code]} for code in codes}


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
    profile: Annotated[str | Absent, Form(description="A JSON SensorProfile (lidar_to_encoder, camera); its parts"
                                          " replace the map's.")] = None,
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


def _profile(text: str | None) -> dict[str, Any] | None:
    if text is None or not text.strip():
        return None
    try:
        profile = SensorProfile.model_validate_json(text)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(part) for part in first["loc"])
        raise BadInput(f"profile{'.' + where if where else ''}: {first['msg']}") from None
    return profile.model_dump(exclude_none=True)


def _origin(northing: float | None, easting: float | None, height: float | None, yaw: float | None) -> Pose | None:
    values = {"origin_northing": northing, "origin_easting": easting, "origin_height": height, "origin_yaw": yaw}
    return Pose(northing, easting, height, yaw) if given_together(values, "a sensor origin") else None  # type: ignore[arg-type]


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
