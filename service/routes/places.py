"""Places of a map: add one (multipart), bulk add from an archive (a job), list, show, delete."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, Path, Query, Response, UploadFile
from fastapi.responses import JSONResponse

from service.archives import parse_tags
from service.deps import Admin, JobRunnerDep, Reader, RetrievalDep, SettingsDep, read_upload
from service.jobs import GEOREFERENCED, PLACES, JobRunner
from service.retrieval import Retrieval
from service.routes import (
    ARCHIVE_LIMIT,
    BODY_ERROR,
    OPTIONAL_AUTH,
    READ_ERRORS,
    WRITE_ERRORS,
    Absent,
    Archive,
    FormFields,
    MapPath,
    OptionalCoordinate,
    OptionalForm,
    SensingFormDep,
    errors,
)
from service.schemas import Coordinate, JobOut, PlaceList, PlaceOut
from service.store import Pose

router = APIRouter(prefix="/v1/maps/{name}/places", tags=["places"])

PlaceId = Annotated[int, Path(ge=1, le=2**62, description="The place's id.")]
UPLOAD_DOC = ("An image (JPEG, PNG) or point cloud (LAS, LAZ, PLY, PCD, .npy, KITTI .bin);"
              " the format is detected from the bytes.")


@router.post(
    "", status_code=201, response_model=PlaceOut, dependencies=[*Admin, *FormFields],
    responses={200: {"model": PlaceOut, "description": "The same file at the same pose was already in the map."},
               **errors(BODY_ERROR, *WRITE_ERRORS)},
    summary="Add one place; returns once it is durable",
)
def add_place(
    name: MapPath,
    retrieval: RetrievalDep,
    settings: SettingsDep,
    file: Annotated[UploadFile, File(description=UPLOAD_DOC)],
    sensing: SensingFormDep,
    northing: Annotated[Coordinate, Form(allow_inf_nan=False, description="Metres.")],
    easting: Annotated[Coordinate, Form(allow_inf_nan=False, description="Metres.")],
    height: OptionalCoordinate = None,
    yaw: Annotated[float | Absent, Form(allow_inf_nan=False, description="Heading in radians.")] = None,
    timestamp: OptionalForm = None,
    tags: Annotated[str | Absent, Form(description='A JSON object of strings, e.g. {"run": "day-1"}.')] = None,
) -> JSONResponse:
    record = retrieval.get_map(name)
    data = read_upload(file, settings.max_body_bytes)
    pose = Pose(northing, easting, height, yaw, timestamp)
    place, created = retrieval.add_place(record, data, pose, parse_tags(tags, "tags"), name=file.filename or "file",
                                         sensing=sensing.over(record))
    body = PlaceOut.of(place, record.name).model_dump(mode="json")
    return JSONResponse(body, status_code=201 if created else 200)


@router.post(
    "/bulk", status_code=202, response_model=JobOut, dependencies=Admin,
    responses=errors(BODY_ERROR, *WRITE_ERRORS),
    summary="Add many places from a tar or zip archive with a places.csv manifest, as a job",
    description="places.csv at the archive's root: `file,northing,easting[,height][,yaw][,timestamp][,tags]`."
    " Follow the job's progress with GET /v1/jobs/{id}. " + ARCHIVE_LIMIT,
)
def add_places_bulk(name: MapPath, retrieval: RetrievalDep, runner: JobRunnerDep, archive: Archive) -> JobOut:
    return _submit(name, retrieval, runner, archive, PLACES)


@router.post(
    "/georeferenced", status_code=202, response_model=JobOut, dependencies=Admin,
    responses=errors(BODY_ERROR, *WRITE_ERRORS),
    summary="Add places cut from georeferenced point-cloud tiles at the poses of a trajectory, as a job",
    description="A tar or zip archive of LAS/LAZ/PLY tiles (any folder; one metric projected CRS, x = easting,"
    " y = northing) and trajectory.csv at its root: `northing,easting,height,yaw[,timestamp][,tags]`, yaw the heading"
    " of the LiDAR's x axis counter-clockwise from grid east (radians), height the LiDAR origin's. For each row the"
    " points inside the encoder's range around the pose are moved into the LiDAR frame, encoded and stored"
    " (service/georef.py). Cloud maps only. Follow the job's progress with GET /v1/jobs/{id}. " + ARCHIVE_LIMIT,
)
def add_places_georeferenced(name: MapPath, retrieval: RetrievalDep, runner: JobRunnerDep, archive: Archive) -> JobOut:
    return _submit(name, retrieval, runner, archive, GEOREFERENCED)


def _submit(name: str, retrieval: Retrieval, runner: JobRunner, archive: UploadFile, kind: str) -> JobOut:
    record = retrieval.get_map(name)
    retrieval.check_model(record)
    return JobOut.of(runner.submit(record, archive.file, kind))


@router.get("", response_model=PlaceList, dependencies=Reader, responses=errors(*READ_ERRORS),
            openapi_extra=OPTIONAL_AUTH, summary="List a map's places in id order")
def list_places(
    name: MapPath,
    retrieval: RetrievalDep,
    offset: Annotated[int, Query(ge=0, le=2**62)] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> PlaceList:
    record = retrieval.get_map(name)
    places = retrieval.store.list_places(record.id, offset, limit)
    return PlaceList(places=[PlaceOut.of(p, record.name) for p in places], total=record.size, offset=offset,
                     limit=limit)


# {place_id:int} routes only numbers here, so GET or DELETE /places/bulk is answered 405 (Allow: POST), not 422.
@router.get("/{place_id:int}", response_model=PlaceOut, dependencies=Reader, responses=errors(*READ_ERRORS),
            openapi_extra=OPTIONAL_AUTH, summary="Show one place")
def show_place(name: MapPath, place_id: PlaceId, retrieval: RetrievalDep) -> PlaceOut:
    record = retrieval.get_map(name)
    return PlaceOut.of(retrieval.store.get_place(record.id, place_id), record.name)


@router.delete("/{place_id:int}", status_code=204, dependencies=Admin, responses=errors(*WRITE_ERRORS),
               summary="Delete one place (from the record, then from the index)")
def delete_place(name: MapPath, place_id: PlaceId, retrieval: RetrievalDep) -> Response:
    record = retrieval.get_map(name)
    retrieval.delete_place(record, place_id)
    return Response(status_code=204)
