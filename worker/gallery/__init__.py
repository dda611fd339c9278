"""The geo-tagged satellite tile gallery: ingest of dataset layouts, vectors and FAISS index on
disk, tile metadata behind a repository (``tiles.TileRepository``; the service's is SQL).

Importing the package is cheap; FAISS and OpenCV load with the submodules.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from worker.gallery.files import GalleryError
    from worker.gallery.indexing import IndexSummary, index_gallery
    from worker.gallery.ingest import GalleryInputError, TileRecord, scan_gallery
    from worker.gallery.store import Gallery, SearchHit
    from worker.gallery.tiles import TileRepository

_EXPORTS = {
    "Gallery": "store",
    "GalleryError": "files",
    "TileRepository": "tiles",
    "SearchHit": "store",
    "GalleryInputError": "ingest",
    "TileRecord": "ingest",
    "scan_gallery": "ingest",
    "IndexSummary": "indexing",
    "index_gallery": "indexing",
}


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(f"worker.gallery.{_EXPORTS[name]}"), name)
    raise AttributeError(name)


__all__ = [
    "Gallery",
    "GalleryError",
    "GalleryInputError",
    "IndexSummary",
    "SearchHit",
    "TileRecord",
    "TileRepository",
    "index_gallery",
    "scan_gallery",
]
