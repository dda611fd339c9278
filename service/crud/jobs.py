"""Job rows: creation and listing for the API; claim, progress and results for the workers.

A worker writes only under the claim token it got from :func:`claim_job`; every write is a
conditional UPDATE on that token and a non-terminal state, so a cancelled job or one re-claimed
after its worker died is never written by the old attempt.
"""

from __future__ import annotations

import shutil
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from sqlalchemy import Connection, bindparam, delete, func, select, update
from sqlalchemy.orm import Session, selectinload

from service.models.base import utcnow
from service.models.jobs import (
    CANCELLED,
    FAILED,
    QUEUED,
    SUCCEEDED,
    TERMINAL_STATES,
    Job,
    JobEvent,
    JobInput,
    JobRender,
    JobResult,
)


def naive_utc(dt: datetime) -> datetime:
    """SQLite hands back naive UTC, PostgreSQL aware datetimes: compare them as naive UTC."""
    return dt.astimezone(UTC).replace(tzinfo=None) if dt.tzinfo else dt


def new_id() -> str:
    return uuid.uuid4().hex


def create_job(
    *, session: Session, job_id: str, kind: str, options: dict[str, Any],
    images: list[str] | None = None, ignored: list[str] | None = None,
    client_id: int | None = None,
) -> Job:
    job = Job(id=job_id, kind=kind, state=QUEUED, progress=0.0, options=options,
              images=images or [], ignored=ignored or [], attempts=0, client_id=client_id)
    session.add(job)
    session.flush()
    return job


def get_job(*, session: Session, job_id: str, with_details: bool = False) -> Job | None:
    stmt = select(Job).where(Job.id == job_id)
    if with_details:
        stmt = stmt.options(selectinload(Job.events), selectinload(Job.result))
    return session.scalars(stmt).one_or_none()


def list_jobs(*, session: Session, limit: int, offset: int,
              client_id: int | None = None) -> tuple[list[Job], int]:
    """Jobs newest first; only ``client_id``'s when given."""
    where = [Job.client_id == client_id] if client_id is not None else []
    total = session.scalar(select(func.count()).select_from(Job).where(*where)) or 0
    rows = session.scalars(
        select(Job).where(*where).order_by(Job.created_at.desc(), Job.id)
        .limit(limit).offset(offset)
    ).all()
    return list(rows), total


def set_task_id(*, session: Session, job_id: str, task_id: str) -> None:
    session.execute(update(Job).where(Job.id == job_id).values(task_id=task_id))


def cancel_job(*, session: Session, job_id: str) -> bool:
    """Mark a not yet finished job cancelled; False if it had already finished."""
    res = session.execute(
        update(Job).where(Job.id == job_id, Job.state.not_in(TERMINAL_STATES))
        .values(state=CANCELLED, finished_at=utcnow(), error="cancelled by request")
    )
    _close_open_events(session, job_id)
    if res.rowcount == 1:
        _drop_inputs(session, job_id)
    return res.rowcount == 1


def _drop_inputs(session: Session, job_id: str) -> None:
    """A finished job's input images leave the database (``job.images`` keeps their names)."""
    session.execute(delete(JobInput).where(JobInput.job_id == job_id))


def remove_job_files(*, jobs_dir: Path, job_id: str) -> None:
    """A job's files on disk (``<jobs_dir>/<job_id>``: upload, images, artefacts), gone; its
    rows are removed with :func:`delete_job`."""
    shutil.rmtree(Path(jobs_dir) / job_id, ignore_errors=True)


def delete_job(*, session: Session, job_id: str) -> None:
    # Explicit child deletes: SQLite enforces ON DELETE CASCADE only with the pragma on.
    for model in (JobRender, JobResult, JobEvent, JobInput):
        session.execute(delete(model).where(model.job_id == job_id))
    session.execute(delete(Job).where(Job.id == job_id))


def get_render(*, session: Session, job_id: str, iteration: int) -> bytes | None:
    return session.scalar(
        select(JobRender.png).where(JobRender.job_id == job_id, JobRender.iteration == iteration)
    )


def render_iterations(*, session: Session, job_id: str) -> list[int]:
    return list(session.scalars(
        select(JobRender.iteration).where(JobRender.job_id == job_id).order_by(JobRender.iteration)
    ))


# What a status read needs: plain columns (Core rows, no ORM identity map or relationship
# loading), because GET /jobs/{id} is polled at hundreds of requests a second (bench/service.py).
_STATUS_COLUMNS = (Job.id, Job.kind, Job.state, Job.progress, Job.iteration, Job.error,
                   Job.created_at, Job.finished_at, Job.options, Job.images, Job.ignored,
                   Job.attempts, Job.started_at, Job.client_id)
_SUMMARY_COLUMNS = _STATUS_COLUMNS[:8] + (Job.client_id,)
_EVENT_COLUMNS = (JobEvent.attempt, JobEvent.stage, JobEvent.started_at, JobEvent.finished_at,
                  JobEvent.fraction, JobEvent.message)


@dataclass(frozen=True)
class JobStatus:
    """A job's row (attribute access, like the model) and its stage events in order."""

    job: Any
    events: list[Any]


# Built once: constructing a select and its cache key per request cost about as much as
# running it.
_SUMMARY = select(*_SUMMARY_COLUMNS).where(Job.id == bindparam("job_id"))
_STATUS = select(*_STATUS_COLUMNS).where(Job.id == bindparam("job_id"))
_EVENTS = select(*_EVENT_COLUMNS).where(JobEvent.job_id == bindparam("job_id")) \
    .order_by(JobEvent.id)


def job_summary(*, session: Session | Connection, job_id: str) -> Any | None:
    """The columns of JobSummary (and client_id) of one job: one indexed row read."""
    return session.execute(_SUMMARY, {"job_id": job_id}).one_or_none()


def job_status(*, session: Session | Connection, job_id: str) -> JobStatus | None:
    row = session.execute(_STATUS, {"job_id": job_id}).one_or_none()
    if row is None:
        return None
    return JobStatus(row, list(session.execute(_EVENTS, {"job_id": job_id}).all()))


def get_result(*, session: Session, job_id: str) -> JobResult | None:
    return session.scalars(select(JobResult).where(JobResult.job_id == job_id)).one_or_none()


def stage_timings(job: Any, events: list[Any]) -> dict[str, float]:
    """Seconds per stage of the latest attempt (``job.attempts``), from the job's events in
    order (the running one counts so far)."""
    now = utcnow()
    out: dict[str, float] = {}
    for ev in events:
        if ev.attempt != job.attempts:
            continue
        seconds = (naive_utc(ev.finished_at or now) - naive_utc(ev.started_at)).total_seconds()
        out[ev.stage] = out.get(ev.stage, 0.0) + max(seconds, 0.0)
    return out


# --- worker side ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Claim:
    job_id: str
    token: str
    attempt: int
    kind: str
    options: dict[str, Any]


class ClaimLost(BaseException):
    """The job was cancelled, or another attempt owns it now: stop working on it.

    A BaseException, like asyncio's CancelledError, so that a pipeline stage's broad
    ``except Exception`` fallback cannot swallow a cancellation raised from its progress callback.
    """

    def __init__(self, state: str | None) -> None:
        super().__init__(f"job is {state or 'gone'}")
        self.state = state


def claim_job(
    *, session: Session, job_id: str, worker: str, stale_after: timedelta, max_attempts: int
) -> Claim | None:
    """Take ownership of a job for one attempt, or None when it must not run now.

    A job runs when it is queued, or when it is running under a claim whose heartbeat is older
    than ``stale_after`` (its worker died). The conditional UPDATE makes two racing workers agree.
    """
    now = utcnow()
    job = session.get(Job, job_id)
    if job is None or job.state in TERMINAL_STATES:
        return None
    fresh = job.heartbeat_at is not None and naive_utc(job.heartbeat_at) > naive_utc(
        now - stale_after)
    if job.claim_token is not None and fresh:
        return None  # a live attempt owns it (a duplicate delivery)
    if job.attempts >= max_attempts:
        session.execute(update(Job).where(Job.id == job_id).values(
            state=FAILED, finished_at=now,
            error=f"gave up after {job.attempts} attempts (the worker died each time)"))
        _drop_inputs(session, job_id)
        return None
    token, attempt, kind, options = uuid.uuid4().hex, job.attempts + 1, job.kind, job.options
    cond = Job.claim_token.is_(None) if job.claim_token is None else (
        Job.claim_token == job.claim_token)
    res = session.execute(
        update(Job).where(Job.id == job_id, Job.state.not_in(TERMINAL_STATES), cond)
        .values(claim_token=token, attempts=Job.attempts + 1, worker=worker, heartbeat_at=now,
                started_at=func.coalesce(Job.started_at, now), progress=0.0, error=None)
    )
    if res.rowcount != 1:
        return None
    _close_open_events(session, job_id)  # of the dead attempt
    return Claim(job_id, token, attempt, kind, dict(options or {}))


def _owned(claim: Claim) -> Any:
    return (Job.id == claim.job_id, Job.claim_token == claim.token,
            Job.state.not_in(TERMINAL_STATES))


def _raise_lost(session: Session, job_id: str) -> None:
    raise ClaimLost(session.scalar(select(Job.state).where(Job.id == job_id)))


def heartbeat(*, session: Session, claim: Claim) -> None:
    res = session.execute(update(Job).where(*_owned(claim)).values(heartbeat_at=utcnow()))
    if res.rowcount != 1:
        _raise_lost(session, claim.job_id)


def record_progress(
    *, session: Session, claim: Claim, stage: str, fraction: float, detail: dict[str, Any]
) -> None:
    """Move the job to ``stage``; a new stage closes the previous event and opens one."""
    now = utcnow()
    values: dict[str, Any] = {"state": stage, "progress": min(max(float(fraction), 0.0), 1.0),
                              "heartbeat_at": now}
    if "iteration" in detail:
        values["iteration"] = int(detail["iteration"])
    res = session.execute(update(Job).where(*_owned(claim)).values(**values))
    if res.rowcount != 1:
        _raise_lost(session, claim.job_id)
    current = session.scalars(
        select(JobEvent).where(JobEvent.job_id == claim.job_id, JobEvent.attempt == claim.attempt,
                               JobEvent.finished_at.is_(None)).order_by(JobEvent.id.desc())
    ).first()
    message = ", ".join(f"{k}={v}" for k, v in detail.items()) or None
    if current is not None and current.stage == stage:
        current.fraction, current.message = values["progress"], message
        return
    if current is not None:
        current.finished_at = now
    session.add(JobEvent(job_id=claim.job_id, attempt=claim.attempt, stage=stage, started_at=now,
                         fraction=values["progress"], message=message))


def finish_job(
    *, session: Session, claim: Claim, result: JobResult, renders: dict[int, bytes]
) -> None:
    """Store the one result of the job and its renders and mark it succeeded, atomically.

    Delete-then-insert under the claim: a re-run after a crash replaces, never duplicates.
    """
    now = utcnow()
    res = session.execute(update(Job).where(*_owned(claim)).values(
        state=SUCCEEDED, progress=1.0, finished_at=now, heartbeat_at=now))
    if res.rowcount != 1:
        _raise_lost(session, claim.job_id)
    session.execute(delete(JobRender).where(JobRender.job_id == claim.job_id))
    session.execute(delete(JobResult).where(JobResult.job_id == claim.job_id))
    result.job_id, result.attempt = claim.job_id, claim.attempt
    session.add(result)
    session.add_all(JobRender(job_id=claim.job_id, iteration=i, png=png)
                    for i, png in sorted(renders.items()))
    _close_open_events(session, claim.job_id, now)
    _drop_inputs(session, claim.job_id)


def fail_job(*, session: Session, claim: Claim, error: str) -> None:
    now = utcnow()
    res = session.execute(update(Job).where(*_owned(claim)).values(
        state=FAILED, error=error, finished_at=now, heartbeat_at=now))
    _close_open_events(session, claim.job_id, now)
    if res.rowcount == 1:
        _drop_inputs(session, claim.job_id)


def release_stale_jobs(*, session: Session, stale_after: timedelta) -> list[tuple[str, str]]:
    """Release the claims of jobs whose worker stopped beating; returns (id, kind) to re-send.

    Releasing (token cleared, back to queued) is what lets the re-sent message claim the job,
    and the conditional UPDATE makes only one of several workers' reapers re-send each job.
    """
    cutoff = utcnow() - stale_after
    stale = session.execute(select(Job.id, Job.kind, Job.claim_token).where(
        Job.claim_token.is_not(None), Job.state.not_in(TERMINAL_STATES),
        Job.heartbeat_at < cutoff)).all()
    released = []
    for job_id, kind, token in stale:
        res = session.execute(update(Job).where(
            Job.id == job_id, Job.claim_token == token, Job.heartbeat_at < cutoff,
        ).values(claim_token=None, state=QUEUED, progress=0.0, iteration=None,
                 sent_at=utcnow()))
        if res.rowcount == 1:
            _close_open_events(session, job_id)
            released.append((job_id, kind))
    return released


def _close_open_events(session: Session, job_id: str, when: datetime | None = None) -> None:
    session.execute(update(JobEvent).where(JobEvent.job_id == job_id,
                                           JobEvent.finished_at.is_(None))
                    .values(finished_at=when or utcnow()))
