"""The gallery with its tile rows in the service's database, and gallery indexing from settings.

The gallery stage (:mod:`worker.gallery`) keeps tile metadata behind the ``TileRepository``
Protocol; this is the SQL implementation, and the place where settings pick the directory,
the database, the extractor and its weights.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from service.config import Settings, get_settings
from service.crud import gallery as crud
from service.db import session_scope
from worker.gallery import indexing
from worker.gallery.indexing import IndexSummary
from worker.gallery.ingest import Layout, TileRecord
from worker.gallery.local_features import default_recipe
from worker.gallery.store import Gallery


class SqlTiles:
    """Tile rows in the ``gallery_tiles`` table; every call is one transaction."""

    def __init__(self, db_url: str) -> None:
        self.db_url = db_url

    def rows(self) -> list[tuple[str, int]]:
        with session_scope(self.db_url) as s:
            return crud.tile_rows(session=s)

    def add(self, tiles: Sequence[TileRecord], rows: Sequence[int], extractor_id: str) -> None:
        with session_scope(self.db_url) as s:
            crud.add_tiles(session=s, tiles=(
                {"tile_id": t.tile_id, "source_path": str(t.path), "lat": t.lat, "lon": t.lon,
                 "extent_m": t.extent_m, "rotation": t.rotation, "extractor_id": extractor_id,
                 "vector_row": int(r)}
                for t, r in zip(tiles, rows, strict=True)))

    def remove(self, tile_ids: Sequence[str]) -> None:
        with session_scope(self.db_url) as s:
            crud.remove_tiles(session=s, tile_ids=list(tile_ids))

    def metadata_by_row(self, rows: set[int]) -> dict[int, dict[str, Any]]:
        with session_scope(self.db_url) as s:
            return crud.tiles_by_row(session=s, rows=rows)


def open_gallery(settings: Settings) -> Gallery:
    """The gallery of ``settings``: its ``gallery_dir``, tile rows in its database, fetched
    weights in its ``weights_dir``. The schema must exist (``service.db.upgrade_database``)."""
    return Gallery(settings.gallery_dir, SqlTiles(settings.resolved_database_url),
                   settings.weights_dir)


def index_gallery(
    path: Path | str,
    layout: Layout | None = None,
    csv: Path | str | None = None,
    extractor: str | None = None,
    settings: Settings | None = None,
    weights: Path | str | None = None,
    progress: Callable[[int], Any] | None = None,
    extractor_options: dict[str, Any] | None = None,
) -> IndexSummary:
    """Add the tiles under ``path`` to the gallery of ``settings``
    (:func:`worker.gallery.indexing.index_gallery` with the settings' choices filled in):
    ``extractor`` defaults to the gallery's own, else ``settings.extractor``; DINOv2 weights
    to ``settings.weights``."""
    settings = settings or get_settings()
    gallery = open_gallery(settings)
    name = extractor or gallery.extractor_name or settings.extractor
    if weights is None and name.startswith("dinov2"):  # GEOLOC_WEIGHTS is DINOv2's
        weights = settings.weights
    return indexing.index_gallery(
        gallery, path, layout, csv, name, device=settings.resolved_device, weights=weights,
        progress=progress, extractor_options=extractor_options,
        tile_features=default_recipe() if settings.tile_features else None)
