"""Liveness, readiness and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, PlainTextResponse

from service import metrics
from service.auth import Credentials, may_read
from service.deps import Reader
from service.routes import OPTIONAL_AUTH, json_errors
from service.schemas import Health, Ready

router = APIRouter()


@router.get("/v1/health", response_model=Health, tags=["system"], summary="The process is alive")
def health() -> Health:
    return Health()


@router.get(
    "/v1/ready", response_model=Ready, tags=["system"],
    summary="Models and every map's index are loaded", openapi_extra=OPTIONAL_AUTH,
    description="Open to probes. Where a read token is configured (VXP_READ_TOKEN), only a client that sends the read"
    " or the admin token gets more than `ready`.",
    responses={503: {"model": Ready, "description": "Still loading."}},
)
def ready(request: Request, credentials: Credentials) -> JSONResponse:
    retrieval = getattr(request.app.state, "retrieval", None)
    is_ready = retrieval is not None and retrieval.ready.is_set()
    body = Ready(ready=is_ready)
    if retrieval is not None and may_read(request.app.state.settings, credentials):
        body = Ready(
            ready=is_ready,
            model_hash=retrieval.model_hash,
            method=retrieval.encoders.manifest.method,
            descriptor_dim=retrieval.dim,
            image_encoder=retrieval.encoders.image_encoder,
            maps=len(retrieval.store.list_maps()) if is_ready else 0,
        )
    return JSONResponse(body.model_dump(exclude_none=True), status_code=200 if is_ready else 503)


@router.get(
    "/metrics", tags=["system"], summary="Prometheus metrics", response_class=PlainTextResponse, dependencies=Reader,
    openapi_extra=OPTIONAL_AUTH,
    responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}, **json_errors(401, 403)},
)
def prometheus() -> PlainTextResponse:
    return PlainTextResponse(metrics.render(), media_type="text/plain; version=0.0.4; charset=utf-8")
