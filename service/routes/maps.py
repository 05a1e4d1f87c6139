"""Maps: create, list, show, delete."""

from __future__ import annotations

from fastapi import APIRouter, Response

from service.deps import Admin, Reader, RetrievalDep
from service.retrieval import Retrieval
from service.routes import BODY_ERROR, OPTIONAL_AUTH, READ_ERRORS, WRITE_ERRORS, MapPath, errors
from service.schemas import MapCreate, MapList, MapOut

router = APIRouter(prefix="/v1/maps", tags=["maps"])


def _out(retrieval: Retrieval, name: str) -> MapOut:
    record = retrieval.get_map(name)
    return MapOut.of(record, retrieval.index_of(record), retrieval.model_hash)


@router.post("", status_code=201, response_model=MapOut, dependencies=Admin,
             responses=errors(BODY_ERROR, *WRITE_ERRORS), summary="Create an empty map")
def create_map(body: MapCreate, retrieval: RetrievalDep) -> MapOut:
    retrieval.create_map(body.name, body.modality, body.index_kind, body.point_layout,
                         body.profile.model_dump(exclude_none=True))
    return _out(retrieval, body.name)


@router.get("", response_model=MapList, dependencies=Reader, responses=errors(*READ_ERRORS),
            openapi_extra=OPTIONAL_AUTH, summary="List maps")
def list_maps(retrieval: RetrievalDep) -> MapList:
    return MapList(maps=[_out(retrieval, record.name) for record in retrieval.store.list_maps()])


@router.get("/{name}", response_model=MapOut, dependencies=Reader, responses=errors(*READ_ERRORS),
            openapi_extra=OPTIONAL_AUTH, summary="Show a map: size, modality, index kind, model hash")
def show_map(name: MapPath, retrieval: RetrievalDep) -> MapOut:
    return _out(retrieval, name)


@router.delete("/{name}", status_code=204, dependencies=Admin, responses=errors(*WRITE_ERRORS),
               summary="Delete a map, its places and its index")
def delete_map(name: MapPath, retrieval: RetrievalDep) -> Response:
    retrieval.delete_map(name)
    return Response(status_code=204)
