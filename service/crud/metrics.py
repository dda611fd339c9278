"""What ``GET /metrics`` reports, read from SQL at scrape time (no state in the API process,
so every API replica reports the same numbers)."""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.crud.jobs import naive_utc
from service.models.jobs import ALL_STATES, Job, JobEvent

STAGE_WINDOW = 10_000  # the latest finished stage events summarised per scrape


def jobs_by_state(*, session: Session) -> dict[tuple[str, str], int]:
    """(kind, state) -> number of stored jobs."""
    rows = session.execute(select(Job.kind, Job.state, func.count()).group_by(Job.kind,
                                                                              Job.state))
    return {(kind, state): int(n) for kind, state, n in rows}


def stage_durations(*, session: Session) -> dict[str, tuple[int, float]]:
    """stage -> (count, total seconds) over the latest finished stage events."""
    rows = session.execute(
        select(JobEvent.stage, JobEvent.started_at, JobEvent.finished_at)
        .where(JobEvent.finished_at.is_not(None)).order_by(JobEvent.id.desc())
        .limit(STAGE_WINDOW))
    out: dict[str, tuple[int, float]] = {}
    for stage, started, finished in rows:
        seconds = max((naive_utc(finished) - naive_utc(started)).total_seconds(), 0.0)
        n, total = out.get(stage, (0, 0.0))
        out[stage] = (n + 1, total + seconds)
    return out


__all__ = ["ALL_STATES", "jobs_by_state", "stage_durations"]
