"""/gallery: what the retrieval gallery holds."""

from __future__ import annotations

from fastapi import APIRouter

from service.api import schemas
from service.api.deps import SessionDep, SettingsDep
from service.crud.gallery import gallery_summary

router = APIRouter(prefix="/gallery", tags=["gallery"])


@router.get("", response_model=schemas.GalleryPublic)
def read_gallery(session: SessionDep, settings: SettingsDep) -> schemas.GalleryPublic:
    """Tile count (and how many are geo-referenced), extractor and FAISS index type."""
    return schemas.GalleryPublic(**gallery_summary(session=session,
                                                   gallery_dir=settings.gallery_dir))
