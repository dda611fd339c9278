"""Jobs, stage events, results, renders; batch evaluations and their scenes.

Hand-written and portable: only types that map on both SQLite and PostgreSQL (JSON is TEXT on
SQLite, LargeBinary is BLOB / bytea); constraint names follow service.models.base's convention.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-12
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def _ts(name: str, nullable: bool = True) -> sa.Column:
    return sa.Column(name, sa.DateTime(timezone=True), nullable=nullable)


def upgrade() -> None:
    _jobs()
    _evaluations()


def _jobs() -> None:
    """Jobs and what they produce: stage events, the result, per-iteration renders."""
    op.create_table(
        "jobs",
        sa.Column("id", sa.String(32), nullable=False),
        sa.Column("kind", sa.String(20), nullable=False),
        sa.Column("state", sa.String(20), nullable=False),
        sa.Column("progress", sa.Float(), nullable=False),
        sa.Column("iteration", sa.Integer(), nullable=True),
        sa.Column("options", sa.JSON(), nullable=False),
        sa.Column("images", sa.JSON(), nullable=False),
        sa.Column("ignored", sa.JSON(), nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("task_id", sa.String(64), nullable=True),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("claim_token", sa.String(32), nullable=True),
        sa.Column("worker", sa.String(200), nullable=True),
        _ts("heartbeat_at"),
        _ts("started_at"),
        _ts("finished_at"),
        _ts("created_at", nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_jobs"),
    )
    op.create_index("ix_jobs_state", "jobs", ["state"])

    op.create_table(
        "job_events",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("job_id", sa.String(32), nullable=False),
        sa.Column("attempt", sa.Integer(), nullable=False),
        sa.Column("stage", sa.String(40), nullable=False),
        _ts("started_at", nullable=False),
        _ts("finished_at"),
        sa.Column("fraction", sa.Float(), nullable=False),
        sa.Column("message", sa.Text(), nullable=True),
        sa.ForeignKeyConstraint(["job_id"], ["jobs.id"], ondelete="CASCADE",
                                name="fk_job_events_job_id_jobs"),
        sa.PrimaryKeyConstraint("id", name="pk_job_events"),
    )
    op.create_index("ix_job_events_job_id", "job_events", ["job_id"])

    op.create_table(
        "job_results",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("job_id", sa.String(32), nullable=False),
        sa.Column("attempt", sa.Integer(), nullable=False),
        sa.Column("mode", sa.String(40), nullable=True),
        sa.Column("top_tile_id", sa.String(200), nullable=True),
        sa.Column("top_score", sa.Float(), nullable=True),
        sa.Column("lat", sa.Float(), nullable=True),
        sa.Column("lon", sa.Float(), nullable=True),
        sa.Column("uncertainty_m", sa.Float(), nullable=True),
        sa.Column("payload", sa.JSON(), nullable=False),
        sa.Column("artefacts", sa.JSON(), nullable=False),
        _ts("created_at", nullable=False),
        sa.ForeignKeyConstraint(["job_id"], ["jobs.id"], ondelete="CASCADE",
                                name="fk_job_results_job_id_jobs"),
        sa.PrimaryKeyConstraint("id", name="pk_job_results"),
        sa.UniqueConstraint("job_id", name="uq_job_results_job_id"),
    )

    op.create_table(
        "job_renders",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("job_id", sa.String(32), nullable=False),
        sa.Column("iteration", sa.Integer(), nullable=False),
        sa.Column("png", sa.LargeBinary(), nullable=False),
        sa.ForeignKeyConstraint(["job_id"], ["jobs.id"], ondelete="CASCADE",
                                name="fk_job_renders_job_id_jobs"),
        sa.PrimaryKeyConstraint("id", name="pk_job_renders"),
        sa.UniqueConstraint("job_id", "iteration", name="uq_job_renders_job_iteration"),
    )
    op.create_index("ix_job_renders_job_id", "job_renders", ["job_id"])


def _evaluations() -> None:
    """Batch evaluations and one row per scene."""
    op.create_table(
        "evaluations",
        sa.Column("id", sa.String(32), nullable=False),
        sa.Column("key", sa.String(64), nullable=False),
        sa.Column("dataset_path", sa.Text(), nullable=False),
        sa.Column("layout", sa.String(20), nullable=False),
        sa.Column("options", sa.JSON(), nullable=False),
        sa.Column("state", sa.String(20), nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        _ts("finished_at"),
        _ts("created_at", nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_evaluations"),
        sa.UniqueConstraint("key", name="uq_evaluations_key"),
    )

    op.create_table(
        "evaluation_scenes",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("evaluation_id", sa.String(32), nullable=False),
        sa.Column("scene_id", sa.String(200), nullable=False),
        sa.Column("images_dir", sa.Text(), nullable=False),
        sa.Column("true_tile_id", sa.String(200), nullable=False),
        sa.Column("truth", sa.JSON(), nullable=False),
        sa.Column("state", sa.String(20), nullable=False),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("claim_token", sa.String(32), nullable=True),
        _ts("heartbeat_at"),
        sa.Column("rank", sa.Integer(), nullable=True),
        sa.Column("ap", sa.Float(), nullable=True),
        sa.Column("error_m", sa.Float(), nullable=True),
        sa.Column("ranking", sa.JSON(), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        _ts("finished_at"),
        sa.ForeignKeyConstraint(["evaluation_id"], ["evaluations.id"], ondelete="CASCADE",
                                name="fk_evaluation_scenes_evaluation_id_evaluations"),
        sa.PrimaryKeyConstraint("id", name="pk_evaluation_scenes"),
        sa.UniqueConstraint("evaluation_id", "scene_id", name="uq_evaluation_scenes_eval_scene"),
    )
    op.create_index("ix_evaluation_scenes_evaluation_id", "evaluation_scenes", ["evaluation_id"])
    op.create_index("ix_evaluation_scenes_state", "evaluation_scenes", ["state"])


def downgrade() -> None:
    op.drop_table("evaluation_scenes")
    op.drop_table("evaluations")
    op.drop_table("job_renders")
    op.drop_table("job_results")
    op.drop_table("job_events")
    op.drop_table("jobs")
