"""Baseline: an empty schema that later revisions build on.

Revision numbers are fixed strings (0001, 0002, ...) so that parallel work lands in a
predictable, linear order: 0002 gallery tiles, 0003 jobs.

Revision ID: 0001
Revises:
Create Date: 2026-12-12
"""

from __future__ import annotations

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    pass


def downgrade() -> None:
    pass
