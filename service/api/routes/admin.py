"""/admin: gallery maintenance, run by workers as jobs. Needs ``Authorization: Bearer``."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Request

from service.api import schemas
from service.api.deps import AdminDep, QueueDep, SessionDep, SettingsDep, base_url
from service.api.submit import submit_job
from service.crud import jobs as crud
from service.crud.gallery import tile_exists
from service.models.jobs import KIND_INDEX_GALLERY, KIND_REMOVE_TILES

_AUTH = {401: {"description": "No bearer token."},
         403: {"description": "Wrong token, or admin routes disabled (no token configured)."}}
router = APIRouter(prefix="/admin", tags=["admin"], dependencies=[AdminDep], responses=_AUTH)


@router.post("/gallery/reindex", status_code=202, response_model=schemas.AdminJobCreated)
def reindex_gallery(body: schemas.ReindexCreate, request: Request, session: SessionDep,
                    settings: SettingsDep, queue: QueueDep) -> schemas.AdminJobCreated:
    """Queue indexing of a gallery folder (a path the workers can read); follow it at
    ``/jobs/{id}``."""
    job_id = crud.new_id()
    submit_job(session=session, queue=queue, settings=settings, job_id=job_id,
               kind=KIND_INDEX_GALLERY, options=body.model_dump(exclude_none=True))
    return schemas.AdminJobCreated(id=job_id,
                                   status_url=f"{base_url(request, settings)}/jobs/{job_id}")


@router.delete("/gallery/tiles/{tile_id}", status_code=202,
               response_model=schemas.AdminJobCreated, responses={404: {}})
def delete_tile(tile_id: Annotated[str, Path(max_length=200)], request: Request,
                session: SessionDep, settings: SettingsDep,
                queue: QueueDep) -> schemas.AdminJobCreated:
    """Queue removal of one tile from index and database (workers own the index files)."""
    if not tile_exists(session=session, tile_id=tile_id):
        raise HTTPException(404, f"no gallery tile {tile_id!r}")
    job_id = crud.new_id()
    submit_job(session=session, queue=queue, settings=settings, job_id=job_id,
               kind=KIND_REMOVE_TILES, options={"tile_ids": [tile_id]})
    return schemas.AdminJobCreated(id=job_id,
                                   status_url=f"{base_url(request, settings)}/jobs/{job_id}")
