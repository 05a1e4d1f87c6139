"""Encode a file to its descriptor; query a map with a file (any modality) or a descriptor."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, UploadFile

from service.deps import Reader, RetrievalDep, SettingsDep, read_upload
from service.errors import Conflict
from service.profiles import camera_warnings
from service.retrieval import MAX_K, Prior
from service.routes import (
    BODY_ERROR,
    OPTIONAL_AUTH,
    READ_ERRORS,
    Absent,
    FormFields,
    MapPath,
    OptionalCoordinate,
    SensingFormDep,
    errors,
    given_together,
)
from service.routes.places import UPLOAD_DOC
from service.schemas import DescriptorQuery, EncodeOut, QueryOut, Radius
from service.timing import handler, stage

router = APIRouter(tags=["query"])
FILE_ERRORS = errors(BODY_ERROR, *READ_ERRORS, 409, 413, 415)


@router.post("/v1/encode", response_model=EncodeOut, dependencies=[*Reader, *FormFields], responses=FILE_ERRORS,
             openapi_extra=OPTIONAL_AUTH, summary="Encode an image or a point cloud to its descriptor")
def encode(
    retrieval: RetrievalDep, settings: SettingsDep, file: Annotated[UploadFile, File(description=UPLOAD_DOC)],
    sensing: SensingFormDep,
) -> EncodeOut:
    with handler():
        how = sensing.over(None)
        name = file.filename or "file"
        with stage("read"):
            data = read_upload(file, settings.max_body_bytes)
        decoded = retrieval.decode(data, name, how)
        descriptor = retrieval.encode(decoded, how, name)
        return EncodeOut(modality=decoded.modality, format=decoded.format, point_layout=decoded.layout,
                         dim=descriptor.shape[0], descriptor=descriptor.tolist(), model_hash=retrieval.model_hash)


@router.post(
    "/v1/maps/{name}/query", response_model=QueryOut, dependencies=[*Reader, *FormFields], responses=FILE_ERRORS,
    openapi_extra=OPTIONAL_AUTH,
    summary="Top-k places of a map for an image or a point cloud (2D-3D, 3D-2D, 2D-2D, 3D-3D)",
    description="The query's modality is detected from the file. A prior (northing, easting, radius: all three)"
    " restricts the answer to places within radius metres.",
)
def query_file(
    name: MapPath,
    retrieval: RetrievalDep,
    settings: SettingsDep,
    file: Annotated[UploadFile, File(description=UPLOAD_DOC)],
    sensing: SensingFormDep,
    k: Annotated[int, Form(ge=1, le=MAX_K)] = 5,
    prior_northing: OptionalCoordinate = None,
    prior_easting: OptionalCoordinate = None,
    prior_radius: Annotated[Radius | Absent, Form(allow_inf_nan=False)] = None,  # the bound inside: the spec has it
) -> QueryOut:
    with handler():
        record = retrieval.get_map(name)
        retrieval.check_model(record)
        prior = _prior(prior_northing, prior_easting, prior_radius)
        how = sensing.over(record)
        filename = file.filename or "file"
        with stage("read"):
            data = read_upload(file, settings.max_body_bytes)
        decoded = retrieval.decode(data, filename, how)
        hits = retrieval.query(record, retrieval.encode(decoded, how, filename), k, prior)
        warnings = camera_warnings(how.profile, record.profile) if decoded.modality == "image" else []
        return QueryOut.of(record.name, decoded.modality, decoded.format, k, hits,
                           list(retrieval.index_of(record).damaged), decoded.layout, warnings)


@router.post("/v1/maps/{name}/query/descriptor", response_model=QueryOut, dependencies=Reader,
             responses=errors(BODY_ERROR, *READ_ERRORS, 409), openapi_extra=OPTIONAL_AUTH,
             summary="Top-k places of a map for a descriptor")
def query_descriptor(name: MapPath, body: DescriptorQuery, retrieval: RetrievalDep) -> QueryOut:
    with handler():
        record = retrieval.get_map(name)
        if body.model_hash is not None and body.model_hash.removeprefix("sha256:") != retrieval.model_hash:
            raise Conflict(f"the descriptor comes from model {body.model_hash[:12]}; the loaded model is"
                           f" {retrieval.model_hash[:12]}")
        descriptor = retrieval.check_descriptor(body.descriptor)
        prior = Prior(body.prior.northing, body.prior.easting, body.prior.radius) if body.prior else None
        hits = retrieval.query(record, descriptor, body.k, prior)
        return QueryOut.of(record.name, "descriptor", "json", body.k, hits, list(retrieval.index_of(record).damaged))


def _prior(northing: float | None, easting: float | None, radius: float | None) -> Prior | None:
    values = {"prior_northing": northing, "prior_easting": easting, "prior_radius": radius}
    return Prior(northing, easting, radius) if given_together(values, "a prior") else None  # type: ignore[arg-type]
