"""Bulk upload jobs: progress of one job."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path

from service.deps import JobRunnerDep, Reader
from service.routes import OPTIONAL_AUTH, READ_ERRORS, errors
from service.schemas import JobOut

router = APIRouter(prefix="/v1/jobs", tags=["places"])


@router.get("/{job_id}", response_model=JobOut, dependencies=Reader, responses=errors(*READ_ERRORS),
            openapi_extra=OPTIONAL_AUTH, summary="Progress and outcome of a bulk upload job")
def show_job(job_id: Annotated[str, Path(max_length=64)], runner: JobRunnerDep) -> JobOut:
    return JobOut.of(runner.store.get_job(job_id))
