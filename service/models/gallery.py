"""Geo-tagged satellite tiles of the retrieval gallery; their vectors live in the FAISS index.

``vector_row`` is the tile's row in the gallery's vector file and its id in the FAISS index
(the files under ``settings.gallery_dir``); the row is renumbered when tiles are removed.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, DateTime, Float, Integer, LargeBinary, String, Text
from sqlalchemy.orm import Mapped, mapped_column

from service.models.base import Base, utcnow


class GalleryTile(Base):
    __tablename__ = "gallery_tiles"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    tile_id: Mapped[str] = mapped_column(String(200), unique=True)
    source_path: Mapped[str] = mapped_column(Text)
    # Null for retrieval-only benchmarks whose tiles carry no geo-reference.
    lat: Mapped[float | None] = mapped_column(Float, nullable=True)
    lon: Mapped[float | None] = mapped_column(Float, nullable=True)
    extent_m: Mapped[float | None] = mapped_column(Float, nullable=True)
    rotation: Mapped[float | None] = mapped_column(Float, nullable=True)  # degrees, 0 = north-up
    extractor_id: Mapped[str] = mapped_column(String(200))
    vector_row: Mapped[int] = mapped_column(Integer, unique=True)
    added_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    # What readers of the gallery see of a tile (its FAISS row and insertion time stay inside).
    JSON_COLUMNS = ("tile_id", "source_path", "lat", "lon", "extent_m", "rotation", "extractor_id")

    def to_json(self) -> dict[str, object]:
        return {c: getattr(self, c) for c in self.JSON_COLUMNS}


class GallerySnapshot(Base):
    """A published version of the gallery's files (vectors, FAISS index, manifest, extractor
    state, tile images) as one tar: a worker whose local copy is older fetches it, checks its
    SHA-256 and swaps it in before its next job."""

    __tablename__ = "gallery_snapshots"

    version: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    sha256: Mapped[str] = mapped_column(String(64))
    size: Mapped[int] = mapped_column(Integer)
    manifest: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    archive: Mapped[bytes] = mapped_column(LargeBinary)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
