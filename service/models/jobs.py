"""Localization jobs (and gallery-index jobs), their stage events, results and renders.

Large artefacts (COLMAP model, .ply splats) stay on disk under ``settings.jobs_dir/<job_id>/``;
SQL keeps what the API serves: state, progress, the ranked result and the per-iteration renders.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import (
    JSON,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import Mapped, mapped_column, relationship

from service.models.base import Base, TimestampMixin

# Job states. The running ones are the pipeline's stages (plus the gallery jobs' stages).
QUEUED = "queued"
RUNNING_STATES = ("reconstructing", "training", "retrieving", "indexing", "removing")
SUCCEEDED, FAILED, CANCELLED = "succeeded", "failed", "cancelled"
TERMINAL_STATES = (SUCCEEDED, FAILED, CANCELLED)
ALL_STATES = (QUEUED, *RUNNING_STATES, *TERMINAL_STATES)

KIND_LOCALIZE, KIND_INDEX_GALLERY, KIND_REMOVE_TILES = "localize", "index_gallery", "remove_tiles"


class Job(TimestampMixin, Base):
    __tablename__ = "jobs"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    kind: Mapped[str] = mapped_column(String(20), default=KIND_LOCALIZE)
    state: Mapped[str] = mapped_column(String(20), default=QUEUED, index=True)
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    iteration: Mapped[int | None] = mapped_column(Integer)  # current refinement iteration
    options: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    images: Mapped[list[str]] = mapped_column(JSON, default=list)  # accepted upload members
    ignored: Mapped[list[str]] = mapped_column(JSON, default=list)  # non-image members, skipped
    error: Mapped[str | None] = mapped_column(Text)
    task_id: Mapped[str | None] = mapped_column(String(64))  # Celery id, for revoke
    # The API client that submitted it (None: admin, CLI or the open development mode).
    client_id: Mapped[int | None] = mapped_column(
        ForeignKey("api_clients.id", ondelete="SET NULL"), index=True)
    # Claim: the attempt that owns the job writes under its token; a re-run after a dead worker
    # takes a new token, so a late write from the old attempt matches nothing.
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    claim_token: Mapped[str | None] = mapped_column(String(32))
    worker: Mapped[str | None] = mapped_column(String(200))
    heartbeat_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    # When the task was last sent (NULL: at creation): a queued job unclaimed long after it
    # was sent, with the queue empty, lost its message and is re-sent by the reaper.
    sent_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    started_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))

    events: Mapped[list[JobEvent]] = relationship(
        back_populates="job", cascade="all, delete-orphan", passive_deletes=True,
        order_by="JobEvent.id",
    )
    result: Mapped[JobResult | None] = relationship(
        back_populates="job", cascade="all, delete-orphan", passive_deletes=True
    )


class JobEvent(Base):
    """One stage of one attempt: opened when the pipeline reports it, closed at the next."""

    __tablename__ = "job_events"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    attempt: Mapped[int] = mapped_column(Integer)
    stage: Mapped[str] = mapped_column(String(40))
    started_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    fraction: Mapped[float] = mapped_column(Float, default=0.0)
    message: Mapped[str | None] = mapped_column(Text)

    job: Mapped[Job] = relationship(back_populates="events")


class JobResult(TimestampMixin, Base):
    """At most one per job (unique job_id): a re-run deletes and re-inserts in one transaction."""

    __tablename__ = "job_results"
    __table_args__ = (UniqueConstraint("job_id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    attempt: Mapped[int] = mapped_column(Integer)
    mode: Mapped[str | None] = mapped_column(String(40))
    top_tile_id: Mapped[str | None] = mapped_column(String(200))
    top_score: Mapped[float | None] = mapped_column(Float)
    lat: Mapped[float | None] = mapped_column(Float)
    lon: Mapped[float | None] = mapped_column(Float)
    uncertainty_m: Mapped[float | None] = mapped_column(Float)
    payload: Mapped[dict[str, Any]] = mapped_column(JSON)  # LocalizationResult.to_json() or stats
    artefacts: Mapped[dict[str, str]] = mapped_column(JSON, default=dict)  # name -> path in job dir

    job: Mapped[Job] = relationship(back_populates="result")


class JobRender(Base):
    __tablename__ = "job_renders"
    __table_args__ = (UniqueConstraint("job_id", "iteration", name="uq_job_renders_job_iteration"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    iteration: Mapped[int] = mapped_column(Integer)
    png: Mapped[bytes] = mapped_column(LargeBinary)


class JobInput(Base):
    """One accepted image of a job's upload: the database carries a job's inputs to whichever
    worker runs it (no shared disk between API and workers)."""

    __tablename__ = "job_inputs"
    __table_args__ = (UniqueConstraint("job_id", "name", name="uq_job_inputs_job_name"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(200))
    data: Mapped[bytes] = mapped_column(LargeBinary)
