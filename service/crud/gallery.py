"""Gallery tile rows in SQL: what the gallery's tile repository and the API read and write.

The API does not open the FAISS index (that is the workers' job, and can be large): its
summary is counted here, the extractor and index kind come from the published manifest.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session

from service.models.gallery import GalleryTile

DELETE_BATCH = 500  # ids per DELETE ... IN (...): far below every backend's parameter limit


def tile_counts(*, session: Session) -> tuple[int, int]:
    """(tiles, tiles with a geo-reference)."""
    count = session.scalar(select(func.count()).select_from(GalleryTile)) or 0
    with_geo = session.scalar(select(func.count()).select_from(GalleryTile)
                              .where(GalleryTile.lat.is_not(None))) or 0
    return count, with_geo


def tile_exists(*, session: Session, tile_id: str) -> bool:
    return session.scalar(select(GalleryTile.id).where(GalleryTile.tile_id == tile_id)) is not None


def tile_rows(*, session: Session) -> list[tuple[str, int]]:
    """Every tile as (tile_id, vector_row)."""
    return [(t, r) for t, r in session.execute(select(GalleryTile.tile_id,
                                                      GalleryTile.vector_row))]


def add_tiles(*, session: Session, tiles: Iterable[dict[str, Any]]) -> None:
    """Insert tile rows: each a dict of the GalleryTile columns."""
    session.add_all(GalleryTile(**t) for t in tiles)


def remove_tiles(*, session: Session, tile_ids: Sequence[str]) -> None:
    for i in range(0, len(tile_ids), DELETE_BATCH):
        session.execute(delete(GalleryTile).where(
            GalleryTile.tile_id.in_(tile_ids[i : i + DELETE_BATCH])))


def tiles_by_row(*, session: Session, rows: Iterable[int]) -> dict[int, dict[str, Any]]:
    tiles = session.scalars(select(GalleryTile).where(GalleryTile.vector_row.in_(rows))).all()
    return {t.vector_row: t.to_json() for t in tiles}


def tiles_by_id(*, session: Session, tile_ids: Iterable[str]) -> dict[str, GalleryTile]:
    ids = sorted(set(tile_ids))
    rows = session.scalars(select(GalleryTile).where(GalleryTile.tile_id.in_(ids))).all()
    return {t.tile_id: t for t in rows}


def known_tile_ids(*, session: Session, tile_ids: Iterable[str]) -> set[str]:
    ids = sorted(set(tile_ids))
    return set(session.scalars(select(GalleryTile.tile_id).where(GalleryTile.tile_id.in_(ids))))


def snapshot_tiles(*, session: Session) -> list[tuple[int, str]]:
    """(vector_row, source_path) of every tile: what a gallery snapshot carries."""
    return [(r, p) for r, p in session.execute(select(GalleryTile.vector_row,
                                                      GalleryTile.source_path))]
