"""Batch evaluations: one row per run over a dataset, one row per scene, filled as scenes finish.

Aggregated metrics are derived from the scene rows on read, never stored twice.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, DateTime, Float, ForeignKey, Integer, String, Text, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column, relationship

from service.models.base import Base, TimestampMixin

# Evaluation states: planning (scenes being enumerated by a worker), running, finished, failed.
PLANNING, RUNNING, FINISHED, FAILED = "planning", "running", "finished", "failed"
SCENE_PENDING, SCENE_RUNNING, SCENE_SUCCEEDED, SCENE_FAILED = (
    "pending", "running", "succeeded", "failed",
)


class Evaluation(TimestampMixin, Base):
    __tablename__ = "evaluations"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    # sha256 of (dataset_path, layout, options): re-posting the same run resumes it.
    key: Mapped[str] = mapped_column(String(64), unique=True)
    dataset_path: Mapped[str] = mapped_column(Text)
    layout: Mapped[str] = mapped_column(String(20))
    options: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    state: Mapped[str] = mapped_column(String(20), default=PLANNING)
    error: Mapped[str | None] = mapped_column(Text)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    # The planner's claim (as a job's): a planner that dies mid-listing stops beating, the
    # reaper releases it and re-sends the plan; ``attempts`` bounds how often.
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    claim_token: Mapped[str | None] = mapped_column(String(32))
    heartbeat_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    # When the plan message was last sent: a planning evaluation nobody claimed long after
    # it was sent lost its message (a broker restarted without persistence) and is re-sent.
    sent_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))

    scenes: Mapped[list[EvaluationScene]] = relationship(
        back_populates="evaluation", cascade="all, delete-orphan", passive_deletes=True,
        order_by="EvaluationScene.id",
    )


class EvaluationScene(Base):
    __tablename__ = "evaluation_scenes"
    __table_args__ = (
        UniqueConstraint("evaluation_id", "scene_id", name="uq_evaluation_scenes_eval_scene"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    evaluation_id: Mapped[str] = mapped_column(
        ForeignKey("evaluations.id", ondelete="CASCADE"), index=True
    )
    scene_id: Mapped[str] = mapped_column(String(200))  # "<id>" or "<id>/<height>" (SUES-200)
    images_dir: Mapped[str] = mapped_column(Text)
    true_tile_id: Mapped[str] = mapped_column(String(200))
    truth: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)  # e.g. true lat/lon
    state: Mapped[str] = mapped_column(String(20), default=SCENE_PENDING, index=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    # Attempts that ended in an error (not a dead worker): the first is retried once.
    failures: Mapped[int] = mapped_column(Integer, default=0)
    claim_token: Mapped[str | None] = mapped_column(String(32))
    heartbeat_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    sent_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))  # last message
    rank: Mapped[int | None] = mapped_column(Integer)  # 1-based rank of the true tile; None: missed
    ap: Mapped[float | None] = mapped_column(Float)
    error_m: Mapped[float | None] = mapped_column(Float)  # metric fix error, when geo-referenced
    ranking: Mapped[list[str] | None] = mapped_column(JSON)  # top tile ids
    # Rank of the true tile after each iteration, T=0 first (None inside: missed at that T);
    # the column is NULL for rows stored before revision 0006: unknown, not "missed".
    iteration_ranks: Mapped[list[int | None] | None] = mapped_column(JSON)
    started_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))  # last claim
    error: Mapped[str | None] = mapped_column(Text)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))

    evaluation: Mapped[Evaluation] = relationship(back_populates="scenes")
