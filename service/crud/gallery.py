"""Read-only gallery summary for the API: tile rows in SQL plus the index manifest on disk.

The API does not open the FAISS index (that is the workers' job, and can be large); the
manifest written beside it (worker.gallery.store) names the extractor and index kind.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.models.gallery import GalleryTile


def gallery_summary(*, session: Session, gallery_dir: Path) -> dict[str, Any]:
    count = session.scalar(select(func.count()).select_from(GalleryTile)) or 0
    with_geo = session.scalar(select(func.count()).select_from(GalleryTile)
                              .where(GalleryTile.lat.is_not(None))) or 0
    from service.crud.transfer import latest_manifest

    # The published snapshot's manifest (API hosts hold no gallery files), else the local one.
    manifest: dict[str, Any] = latest_manifest(session=session) or {}
    path = gallery_dir / "manifest.json"
    if not manifest and path.is_file():
        try:
            manifest = json.loads(path.read_text())
        except ValueError:
            manifest = {}
    return {"count": count, "with_geo": with_geo, "extractor": manifest.get("extractor_name"),
            "index_type": (manifest.get("index") or {}).get("kind")}


def tile_exists(*, session: Session, tile_id: str) -> bool:
    return session.scalar(select(GalleryTile.id).where(GalleryTile.tile_id == tile_id)) is not None
