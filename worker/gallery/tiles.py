"""Where the gallery keeps its tile metadata: behind this Protocol, so the stage never sees SQL.

The service's implementation keeps the rows in the ``gallery_tiles`` table
(``service.jobs.gallery.SqlTiles``); the gallery only needs these four operations.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

from worker.gallery.ingest import TileRecord


class TileRepository(Protocol):
    def rows(self) -> list[tuple[str, int]]:
        """Every tile as (tile_id, vector_row)."""
        ...

    def add(self, tiles: Sequence[TileRecord], rows: Sequence[int], extractor_id: str) -> None:
        """Record ``tiles`` at vector ``rows``, durable on return (one transaction)."""
        ...

    def remove(self, tile_ids: Sequence[str]) -> None:
        """Forget ``tile_ids``, durable on return."""
        ...

    def metadata_by_row(self, rows: set[int]) -> dict[int, dict[str, Any]]:
        """vector_row -> {tile_id, source_path, lat, lon, extent_m, rotation, extractor_id}."""
        ...
