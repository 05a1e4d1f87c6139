"""Maps: create, list, show, delete."""

from __future__ import annotations

from fastapi import APIRouter, Response

from service.deps import Admin, Reader, ServiceDep
from service.routes import BODY_ERROR, OPTIONAL_AUTH, READ_ERRORS, WRITE_ERRORS, MapPath, errors
from service.schemas import MapCreate, MapList, MapOut

router = APIRouter(prefix="/v1/maps", tags=["maps"])


def _out(service: ServiceDep, name: str) -> MapOut:
    record = service.get_map(name)
    return MapOut.of(record, service.index_of(record).size, service.model_hash)


@router.post("", status_code=201, response_model=MapOut, dependencies=Admin,
             responses=errors(BODY_ERROR, *WRITE_ERRORS), summary="Create an empty map")
def create_map(body: MapCreate, service: ServiceDep) -> MapOut:
    service.create_map(body.name, body.modality, body.index_kind)
    return _out(service, body.name)


@router.get("", response_model=MapList, dependencies=Reader, responses=errors(*READ_ERRORS),
            openapi_extra=OPTIONAL_AUTH, summary="List maps")
def list_maps(service: ServiceDep) -> MapList:
    return MapList(maps=[_out(service, record.name) for record in service.store.list_maps()])


@router.get("/{name}", response_model=MapOut, dependencies=Reader, responses=errors(*READ_ERRORS),
            openapi_extra=OPTIONAL_AUTH, summary="Show a map: size, modality, index kind, model hash")
def show_map(name: MapPath, service: ServiceDep) -> MapOut:
    return _out(service, name)


@router.delete("/{name}", status_code=204, dependencies=Admin, responses=errors(*WRITE_ERRORS),
               summary="Delete a map, its places and its index")
def delete_map(name: MapPath, service: ServiceDep) -> Response:
    service.delete_map(name)
    return Response(status_code=204)
