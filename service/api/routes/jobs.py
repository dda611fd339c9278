"""/jobs: submit a zip of drone images, follow the job, fetch renders, cancel or delete."""

from __future__ import annotations

from pathlib import PurePosixPath
from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Query, Request, Response
from pydantic import ValidationError
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from service.api import schemas
from service.api.deps import Caller, CallerDep, QueueDep, SessionDep, SettingsDep, base_url
from service.api.submit import (
    discard_job,
    parse_options_json,
    read_job_form,
    submit_job,
)
from service.crud import jobs as crud
from service.db import get_engine
from service.models.jobs import KIND_LOCALIZE, TERMINAL_STATES, Job, JobResult
from service.uploads import UploadError, UploadLimits, UploadReport, ZipSink

router = APIRouter(prefix="/jobs", tags=["jobs"], responses={
    401: {"description": "API keys are required (GEOLOC_REQUIRE_API_KEYS) and none, or an "
                         "unknown or revoked one, was sent."}})

# Bounds of every integer and id in paths and queries: a value past them is a 422, never an
# integer overflow in the database.
MAX_OFFSET = 1_000_000_000
MAX_RENDER_ITERATION = 10_000
JobId = Annotated[str, Path(min_length=1, max_length=64, description="Job id.")]

_ERRORS = {
    413: {"description": "Upload, options, or the zip's inflated images exceed the caps. "
                         "Body: {\"detail\": reason}, like every 413 of the API."},
    415: {"description": "The upload is not a zip archive."},
    422: {"description": "Bad options, hostile or corrupt zip, or fewer than 3 usable images."},
    503: {"description": "The task queue is unreachable; nothing was kept."},
}
# The body is parsed by hand (streamed into the job folder), so the form is declared here.
_FORM = {"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
    "type": "object", "required": ["file"], "properties": {
        "file": {"type": "string", "format": "binary",
                 "description": "Zip of >= 3 JPEG/PNG drone images."},
        "options": {"type": "string", "description": "JSON object, see JobOptions."},
    }}}}}}


def _parse_options(raw: str | None) -> schemas.JobOptions:
    try:
        return schemas.JobOptions.model_validate(parse_options_json(raw))
    except (ValueError, ValidationError, RecursionError) as exc:
        raise HTTPException(422, f"invalid options: {exc}") from exc


def _extract(sink: ZipSink, limits: UploadLimits) -> UploadReport:
    try:
        return sink.extract(limits)
    except UploadError as exc:
        raise HTTPException(exc.status, exc.message) from exc


@router.post("", status_code=202, response_model=schemas.JobCreated, responses=_ERRORS,
             openapi_extra=_FORM)
async def create_job(
    request: Request, session: SessionDep, settings: SettingsDep, queue: QueueDep,
    caller: CallerDep,
) -> schemas.JobCreated:
    """Accept a zip of oblique drone photos of one place and queue its localization."""
    job_id = crud.new_id()
    form = await read_job_form(request, settings.jobs_dir / job_id, settings.upload_max_bytes)
    assert form.sink is not None
    try:
        opts = _parse_options(form.options)
    except BaseException:  # a refusal, or a bug: either way the upload is not kept
        form.sink.discard()
        raise
    limits = UploadLimits(settings.upload_max_bytes, settings.upload_max_unzipped_bytes,
                          settings.upload_max_members, settings.upload_max_image_pixels)
    report = await run_in_threadpool(_extract, form.sink, limits)
    await run_in_threadpool(
        lambda: submit_job(session=session, queue=queue, settings=settings, job_id=job_id,
                           kind=KIND_LOCALIZE, options=opts.model_dump(exclude_none=True),
                           images=report.images, ignored=report.ignored,
                           client_id=caller.client_id))
    return schemas.JobCreated(id=job_id, state="queued",
                              status_url=f"{base_url(request, settings)}/jobs/{job_id}",
                              images=len(report.images), ignored=report.ignored)


@router.get("", response_model=schemas.JobsPublic)
def list_jobs(
    session: SessionDep,
    caller: CallerDep,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    offset: Annotated[int, Query(ge=0, le=MAX_OFFSET)] = 0,
) -> schemas.JobsPublic:
    """Jobs, newest first: the caller's own (all of them for the admin token)."""
    rows, total = crud.list_jobs(session=session, limit=limit, offset=offset,
                                 client_id=caller.client_id)
    return schemas.JobsPublic(data=[schemas.JobSummary.model_validate(j) for j in rows],
                              total=total, limit=limit, offset=offset)


def _job_or_404(session: SessionDep, caller: CallerDep, job_id: str) -> Job:
    job = crud.get_job(session=session, job_id=job_id)
    # Another client's job is "not found" too: its existence is none of the caller's business.
    if job is None or not caller.owns(job.client_id):
        raise HTTPException(404, f"no job {job_id}")
    return job


def _read_job(url: str, caller: Caller, job_id: str, render_root: str) -> schemas.JobPublic:
    # A plain connection, no ORM session: the running job's poll is two Core reads.
    with get_engine(url).connect() as conn:
        status = crud.job_status(session=conn, job_id=job_id)
        if status is None or not caller.owns(status.job.client_id):
            raise HTTPException(404, f"no job {job_id}")
        job, result = status.job, None
        # Only a finished job has a result row: a running one is two indexed reads.
        if job.state in TERMINAL_STATES:
            with Session(bind=conn) as session:
                row = crud.get_result(session=session, job_id=job_id)
                if row is not None:
                    rendered = set(crud.render_iterations(session=session, job_id=job_id))
                    result = _result_public(job.kind, row, render_root, rendered)
    return schemas.JobPublic(
        **schemas.JobSummary.model_validate(job).model_dump(),
        options=job.options, images=job.images, ignored=job.ignored, attempts=job.attempts,
        started_at=job.started_at, stage_timings=crud.stage_timings(job, status.events),
        events=[schemas.StageEvent.model_validate(e) for e in status.events], result=result)


@router.get("/{job_id}", response_model=schemas.JobPublic, responses={404: {}})
async def read_job(job_id: JobId, request: Request, settings: SettingsDep,
                   caller: CallerDep) -> schemas.JobPublic:
    """State, progress, stage timings, error reason, and the result once it succeeded."""
    # async with one thread-pool hop for all its SQL: this is the route clients poll.
    return await run_in_threadpool(_read_job, settings.resolved_database_url, caller, job_id,
                                   f"{base_url(request, settings)}/jobs/{job_id}/renders")


def _read_state(url: str, caller: Caller, job_id: str) -> schemas.JobSummary:
    with get_engine(url).connect() as conn:
        row = crud.job_summary(session=conn, job_id=job_id)
    if row is None or not caller.owns(row.client_id):
        raise HTTPException(404, f"no job {job_id}")
    return schemas.JobSummary.model_validate(row)


@router.get("/{job_id}/state", response_model=schemas.JobSummary, responses={404: {}})
async def read_job_state(job_id: JobId, settings: SettingsDep,
                         caller: CallerDep) -> schemas.JobSummary:
    """State, progress and iteration only (one row read): what a progress display polls."""
    return await run_in_threadpool(_read_state, settings.resolved_database_url, caller, job_id)


def _result_public(kind: str, r: JobResult, render_root: str,
                   rendered: set[int]) -> schemas.JobResultPublic:
    p = r.payload or {}
    is_localization = kind == KIND_LOCALIZE
    artefact_root = render_root.rsplit("/", 1)[0] + "/artefacts"
    location = None
    if r.lat is not None and r.lon is not None:
        location = schemas.GeoFixPublic(lat=r.lat, lon=r.lon, uncertainty_m=r.uncertainty_m)
    iterations = [
        schemas.IterationPublic(
            iteration=it["iteration"], ranking=it.get("ranking", [])[:10],
            inliers=it.get("inliers", {}),
            render_url=f"{render_root}/{it['iteration']}" if it["iteration"] in rendered
            else None,
            accepted=it.get("accepted", []), match_views=it.get("match_views", {}),
            match_pictures={t: f"{artefact_root}/{PurePosixPath(rel).stem}.png"
                            for t, rel in (it.get("match_pictures") or {}).items()})
        for it in (p.get("iterations", []) if is_localization else [])
    ]
    return schemas.JobResultPublic(
        mode=r.mode, top_tile_id=r.top_tile_id, top_score=r.top_score, location=location,
        ranking=p.get("ranking", [])[:50] if is_localization else [], iterations=iterations,
        timings=p.get("timings", {}) if is_localization else {},
        notes=p.get("notes", []) if is_localization else [], artefacts=r.artefacts or {},
        payload=None if is_localization else p)


@router.get(
    "/{job_id}/renders/{iteration}",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}, "description": "384x384 PNG render."},
               404: {}},
)
def read_render(
    job_id: JobId,
    iteration: Annotated[int, Path(ge=0, le=MAX_RENDER_ITERATION)],
    session: SessionDep,
    caller: CallerDep,
) -> Response:
    """The orthographic render the job selected at ``iteration`` (0 = initial)."""
    _job_or_404(session, caller, job_id)
    png = crud.get_render(session=session, job_id=job_id, iteration=iteration)
    if png is None:
        raise HTTPException(404, f"no render {iteration} for job {job_id}")
    return Response(png, media_type="image/png",
                    # private: a shared cache must not hand the owner's render to others
                    headers={"Cache-Control": "private, max-age=31536000, immutable"})


@router.delete("/{job_id}", status_code=204, responses={404: {}})
def delete_job(job_id: JobId, session: SessionDep, settings: SettingsDep, queue: QueueDep,
               caller: CallerDep) -> None:
    """Cancel a queued or running job (a running worker stops at its next stage boundary), or
    remove a finished one with its files."""
    job = _job_or_404(session, caller, job_id)
    if job.state not in TERMINAL_STATES and crud.cancel_job(session=session, job_id=job_id):
        session.commit()
        if job.task_id:
            queue.revoke(job.task_id)
        # Its files go now; a worker still running it removes what it writes when it stops.
        crud.remove_job_files(jobs_dir=settings.jobs_dir, job_id=job_id)
        return
    discard_job(session=session, settings=settings, job_id=job_id)
