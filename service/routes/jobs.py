"""Bulk upload jobs: list them (admin), show one, cancel one (admin)."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Path, Query

from service.deps import Admin, JobRunnerDep, Reader
from service.routes import OPTIONAL_AUTH, READ_ERRORS, WRITE_ERRORS, errors
from service.schemas import NAME_PATTERN, JobList, JobOut

router = APIRouter(prefix="/v1/jobs", tags=["places"])

JobId = Annotated[str, Path(max_length=64)]
# The statuses of the record: a paused job is 'running' there (and resumes so after a restart).
RecordStatus = Literal["queued", "running", "done", "failed", "cancelled", "map deleted"]


@router.get("", response_model=JobList, dependencies=Admin, responses=errors(*READ_ERRORS),
            summary="List bulk upload jobs, newest first")
def list_jobs(
    runner: JobRunnerDep,
    map: Annotated[str | None, Query(pattern=NAME_PATTERN, description="Only this map's jobs (a deleted map's"
                                     " too).")] = None,
    status: Annotated[list[RecordStatus] | None, Query(description="Only jobs of these statuses (repeat the"
                                                     " parameter for several); running includes paused.")] = None,
    offset: Annotated[int, Query(ge=0, le=2**62)] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> JobList:
    jobs, total = runner.store.list_jobs(map, tuple(status or ()), offset, limit)
    return JobList(jobs=[JobOut.of(job, runner.paused.get(job.id)) for job in jobs], total=total, offset=offset,
                   limit=limit)


@router.get("/{job_id}", response_model=JobOut, dependencies=Reader, responses=errors(*READ_ERRORS),
            openapi_extra=OPTIONAL_AUTH, summary="Progress and outcome of a bulk upload job")
def show_job(job_id: JobId, runner: JobRunnerDep) -> JobOut:
    return JobOut.of(runner.store.get_job(job_id), runner.paused.get(job_id))


@router.post("/{job_id}/cancel", response_model=JobOut, dependencies=Admin, responses=errors(*WRITE_ERRORS),
             summary="Cancel a queued or running job",
             description="A queued job is cancelled at once; a running one stops before its next row, and the places"
             " it added so far stay in the map (each records the job's id). The status is 'cancelled' from this answer"
             " on, the archive is deleted. 409 if the job has ended already.")
def cancel_job(job_id: JobId, runner: JobRunnerDep) -> JobOut:
    return JobOut.of(runner.cancel(job_id))
