"""Evaluation scenes keep each iteration's rank of the true tile and when their run started.

The evaluation page reports R@1 per refinement iteration and an ETA from measured scene times;
rows written before this revision have neither and read as unknown (NULL).

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-17
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("evaluation_scenes") as batch:
        batch.add_column(sa.Column("iteration_ranks", sa.JSON(), nullable=True))
        batch.add_column(sa.Column("started_at", sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("evaluation_scenes") as batch:
        batch.drop_column("started_at")
        batch.drop_column("iteration_ranks")
