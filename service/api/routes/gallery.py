"""/gallery: what the retrieval gallery holds."""

from __future__ import annotations

from fastapi import APIRouter

from service.api import schemas
from service.api.deps import SessionDep, SettingsDep
from service.crud.gallery import tile_counts
from service.crud.transfer import latest_manifest
from worker.gallery.files import GalleryError, read_manifest

router = APIRouter(prefix="/gallery", tags=["gallery"])


@router.get("", response_model=schemas.GalleryPublic)
def read_gallery(session: SessionDep, settings: SettingsDep) -> schemas.GalleryPublic:
    """Tile count (and how many are geo-referenced), extractor and FAISS index type."""
    count, with_geo = tile_counts(session=session)
    # The published snapshot's manifest (API hosts hold no gallery files), else the local one.
    manifest = latest_manifest(session=session) or {}
    if not manifest:
        try:
            manifest = read_manifest(settings.gallery_dir)
        except GalleryError:
            manifest = {}
    return schemas.GalleryPublic(count=count, with_geo=with_geo,
                                 extractor=manifest.get("extractor_name"),
                                 index_type=(manifest.get("index") or {}).get("kind"))
