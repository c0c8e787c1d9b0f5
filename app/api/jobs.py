from __future__ import annotations

from fastapi import APIRouter

from app.api.params import INVALID_REQUEST, JobId
from app.deps import AdminDep, SessionDep
from app.schemas.common import ErrorBody
from app.schemas.jobs import JobOut
from app.services import jobs

router = APIRouter(
    prefix="/v1/jobs",
    tags=["jobs"],
    responses={401: {"model": ErrorBody}, 404: {"model": ErrorBody}, **INVALID_REQUEST},
)


@router.get("/{job_id}", response_model=JobOut)
def get_job(job_id: JobId, _: AdminDep, session: SessionDep) -> JobOut:
    """A training or walk job: its state, progress, and its result or error once finished."""
    job = jobs.get_job(session, job_id)
    return JobOut(
        id=job.id,
        state=job.state,
        progress=job.progress,
        message=job.message,
        error=job.error,
        building_id=job.building_id,
        kind=job.kind,
        created_at=job.created_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
        result=job.result,
    )
