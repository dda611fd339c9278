"""Gallery tiles: geo-reference and FAISS row of each indexed satellite tile.

Hand-written and portable (SQLite and PostgreSQL); constraint names follow
service.models.base's naming convention.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-12
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "gallery_tiles",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("tile_id", sa.String(200), nullable=False),
        sa.Column("source_path", sa.Text(), nullable=False),
        sa.Column("lat", sa.Float(), nullable=True),
        sa.Column("lon", sa.Float(), nullable=True),
        sa.Column("extent_m", sa.Float(), nullable=True),
        sa.Column("rotation", sa.Float(), nullable=True),
        sa.Column("extractor_id", sa.String(200), nullable=False),
        sa.Column("vector_row", sa.Integer(), nullable=False),
        sa.Column("added_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_gallery_tiles"),
        sa.UniqueConstraint("tile_id", name="uq_gallery_tiles_tile_id"),
        sa.UniqueConstraint("vector_row", name="uq_gallery_tiles_vector_row"),
    )


def downgrade() -> None:
    op.drop_table("gallery_tiles")
