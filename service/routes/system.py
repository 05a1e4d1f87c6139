"""Liveness, readiness and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, PlainTextResponse

from service import metrics
from service.schemas import Health, Ready

router = APIRouter()


@router.get("/v1/health", response_model=Health, tags=["system"], summary="The process is alive")
def health() -> Health:
    return Health()


@router.get(
    "/v1/ready", response_model=Ready, tags=["system"], summary="Models and every map's index are loaded",
    responses={503: {"model": Ready, "description": "Still loading."}},
)
def ready(request: Request) -> JSONResponse:
    retrieval = getattr(request.app.state, "retrieval", None)
    is_ready = retrieval is not None and retrieval.ready.is_set()
    body = Ready(
        ready=is_ready,
        model_hash=retrieval.model_hash if retrieval else "",
        method=retrieval.encoders.manifest.method if retrieval else "",
        descriptor_dim=retrieval.dim if retrieval else 0,
        image_encoder=retrieval.encoders.image_encoder if retrieval else "",
        maps=len(retrieval.store.list_maps()) if is_ready else 0,
    )
    return JSONResponse(body.model_dump(), status_code=200 if is_ready else 503)


@router.get(
    "/metrics", tags=["system"], summary="Prometheus metrics", response_class=PlainTextResponse,
    responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}},
)
def prometheus() -> PlainTextResponse:
    return PlainTextResponse(metrics.render(), media_type="text/plain; version=0.0.4; charset=utf-8")
