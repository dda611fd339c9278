"""Every kind of work a worker claims can be released: the planner of an evaluation claims it
(token, heartbeat, attempts) like a job; jobs, scenes and evaluations record when their message
was last sent, so that work whose message a broker lost is re-sent; scenes count the attempts
that ended in an error (the first is retried once).

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-17
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("evaluations") as batch:
        batch.add_column(sa.Column("attempts", sa.Integer(), nullable=False,
                                   server_default="0"))
        batch.add_column(sa.Column("claim_token", sa.String(32), nullable=True))
        batch.add_column(sa.Column("heartbeat_at", sa.DateTime(timezone=True), nullable=True))
        batch.add_column(sa.Column("sent_at", sa.DateTime(timezone=True), nullable=True))
    with op.batch_alter_table("evaluation_scenes") as batch:
        batch.add_column(sa.Column("failures", sa.Integer(), nullable=False,
                                   server_default="0"))
        batch.add_column(sa.Column("sent_at", sa.DateTime(timezone=True), nullable=True))
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("sent_at", sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("sent_at")
    with op.batch_alter_table("evaluation_scenes") as batch:
        batch.drop_column("sent_at")
        batch.drop_column("failures")
    with op.batch_alter_table("evaluations") as batch:
        batch.drop_column("sent_at")
        batch.drop_column("heartbeat_at")
        batch.drop_column("claim_token")
        batch.drop_column("attempts")
