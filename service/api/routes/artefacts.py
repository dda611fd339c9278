"""Read-only downloads of a job's outputs: GeoJSON, trained splats, COLMAP model, renders, match
pictures, drone view thumbnails and gallery tile images.

Every name is checked against a strict pattern and then looked up in the list of what the job
really produced (paths come from the job's stored result, never from the request), and every
resolved path must stay inside the job's folder: no request can reach another file.
"""

from __future__ import annotations

import io
import re
import zipfile
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Request, Response
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, JSONResponse

from service.api.deps import Caller, CallerDep, SessionDep, SettingsDep, base_url
from service.config import Settings
from service.crud import jobs as crud
from service.models.gallery import GalleryTile
from service.models.jobs import KIND_LOCALIZE, SUCCEEDED, Job
from worker.images import read_image

router = APIRouter(tags=["artefacts"])

JOB_ID = r"^[0-9a-f]{32}$"  # crud.new_id(): uuid4().hex
ARTEFACT_NAME = r"^[A-Za-z0-9][A-Za-z0-9_-]{0,100}\.(ply|zip|png)$"
TILE_ID = r"^[^/\\\x00-\x1f]{1,200}$"  # only ever a database key, never a path
JobId = Annotated[str, PathParam(pattern=JOB_ID, description="Job id (32 hex digits).")]
# private: a job's files are its owner's (a shared cache must not hand them to another caller)
_IMMUTABLE = {"Cache-Control": "private, max-age=3600"}
_MEDIA = {".ply": "application/octet-stream", ".zip": "application/zip", ".png": "image/png"}


def _job(session: SessionDep, caller: Caller, job_id: str) -> Job:
    job = crud.get_job(session=session, job_id=job_id, with_details=True)
    # Another client's job is "not found", as on /jobs/{id}.
    if job is None or not caller.owns(job.client_id):
        raise HTTPException(404, f"no job {job_id}")
    return job


def _finished_localization(job: Job) -> Job:
    if job.kind != KIND_LOCALIZE:
        raise HTTPException(404, f"job {job.id} is a {job.kind} job: it has no localization")
    if job.state != SUCCEEDED or job.result is None:
        why = f": {job.error}" if job.error else ""
        raise HTTPException(409, f"job {job.id} is {job.state}{why}; it has no result yet")
    return job


def _inside(root: Path, rel: str) -> Path:
    """``root/rel`` if it is a file that really lies under ``root`` (no links out)."""
    root = root.resolve()
    path = (root / rel).resolve()
    if not path.is_relative_to(root) or not (path.is_file() or path.is_dir()):
        raise HTTPException(404, "artefact missing on disk (the job's files were removed?)")
    return path


def catalogue(job: Job, settings: Settings) -> dict[str, str]:
    """Download name -> path relative to the job dir, for everything the job produced."""
    r = job.result
    if r is None:
        return {}
    out: dict[str, str] = {}
    for key, rel in sorted((r.artefacts or {}).items()):
        kind, _, stem = key.partition(":")
        safe = re.sub(r"[^A-Za-z0-9_-]", "_", stem)[:80] or "model"
        if kind == "splat":
            out[f"splat-{safe}.ply"] = rel
        elif kind == "colmap":
            out[f"colmap-{safe}.zip"] = rel
    for it in (r.payload or {}).get("iterations", []):
        if it.get("render_path"):
            out[f"render-T{int(it['iteration'])}.png"] = it["render_path"]
        if it.get("mosaic_path"):
            out[f"mosaic-T{int(it['iteration'])}.png"] = it["mosaic_path"]
        for rel in (it.get("match_pictures") or {}).values():
            out[Path(rel).stem + ".png"] = rel
    return {name: rel for name, rel in out.items() if re.match(ARTEFACT_NAME, name)}


@router.get("/jobs/{job_id}/result.geojson", responses={404: {}, 409: {}},
            response_class=JSONResponse)
def read_geojson(job_id: JobId, session: SessionDep, caller: CallerDep) -> JSONResponse:
    """The fix (Point, ``uncertainty_m``) and the ranked tiles (Polygons with rank, score,
    inliers) as an RFC 7946 FeatureCollection, WGS84 lon/lat."""
    from worker.geojson import MEDIA_TYPE, feature_collection
    from worker.result import LocalizationResult

    job = _finished_localization(_job(session, caller, job_id))
    assert job.result is not None
    try:
        doc = feature_collection(LocalizationResult.from_json(job.result.payload or {}))
    except (KeyError, TypeError, ValueError) as exc:
        raise HTTPException(500, f"stored result of job {job_id} is unusable: {exc}") from exc
    return JSONResponse(doc, media_type=MEDIA_TYPE, headers={
        "Content-Disposition": f'inline; filename="geoloc-{job_id}.geojson"'})


@router.get("/jobs/{job_id}/artefacts", responses={404: {}, 409: {}})
def list_artefacts(job_id: JobId, request: Request, session: SessionDep,
                   settings: SettingsDep, caller: CallerDep) -> dict[str, str]:
    """Download name -> URL of every artefact the job kept."""
    job = _finished_localization(_job(session, caller, job_id))
    root = f"{base_url(request, settings)}/jobs/{job_id}/artefacts"
    return {name: f"{root}/{name}" for name in catalogue(job, settings)}


@router.get("/jobs/{job_id}/artefacts/{name}", response_class=Response,
            responses={200: {"content": {"application/octet-stream": {}, "image/png": {},
                                         "application/zip": {}}}, 404: {}, 409: {}})
def read_artefact(
    job_id: JobId,
    name: Annotated[str, PathParam(pattern=ARTEFACT_NAME)],
    session: SessionDep,
    settings: SettingsDep,
    caller: CallerDep,
) -> Response:
    """One artefact by the name ``GET /jobs/{id}/artefacts`` lists: ``splat-*.ply`` (3DGS
    point cloud), ``colmap-*.zip`` (the COLMAP model folder), ``render-T<t>.png``,
    ``match-T<t>-<rank>.png``."""
    job = _finished_localization(_job(session, caller, job_id))
    rel = catalogue(job, settings).get(name)
    if rel is None:
        raise HTTPException(404, f"job {job_id} has no artefact {name!r}")
    path = _inside(settings.jobs_dir / job_id, rel)
    suffix = Path(name).suffix
    disposition = "inline" if suffix == ".png" else "attachment"
    headers = {**_IMMUTABLE, "Content-Disposition": f'{disposition}; filename="{name}"'}
    if suffix == ".zip":
        if not path.is_dir():
            raise HTTPException(404, f"artefact {name!r} is not a model folder")
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
            for p in sorted(path.rglob("*")):
                if p.is_file() and not p.is_symlink():
                    zf.write(p, f"{Path(name).stem}/{p.relative_to(path).as_posix()}")
        return Response(buf.getvalue(), media_type=_MEDIA[".zip"], headers=headers)
    if not path.is_file():
        raise HTTPException(404, f"artefact {name!r} is missing on disk")
    return FileResponse(path, media_type=_MEDIA[suffix], headers=headers)


def _thumbnail(path: Path, max_side: int) -> bytes:
    import cv2

    img = read_image(path)
    if img is None:
        raise HTTPException(404, f"{path.name} is not a readable image")
    h, w = img.shape[:2]
    s = min(1.0, max_side / max(h, w))
    if s < 1.0:
        img = cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))),
                         interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
    if not ok:
        raise HTTPException(500, f"cannot encode {path.name}")
    return buf.tobytes()


@router.get("/jobs/{job_id}/views/{index}", response_class=Response,
            responses={200: {"content": {"image/jpeg": {}}}, 404: {}})
def read_view(
    job_id: JobId,
    index: Annotated[int, PathParam(ge=0, le=100_000)],
    session: SessionDep,
    settings: SettingsDep,
    caller: CallerDep,
    size: Annotated[int, Query(ge=16, le=1024)] = 256,
) -> Response:
    """Thumbnail (JPEG, longer side ``size``) of the job's ``index``-th uploaded drone view."""
    job = _job(session, caller, job_id)
    names = list(job.images or [])
    if index >= len(names):
        raise HTTPException(404, f"job {job_id} has {len(names)} views, no view {index}")
    path = _inside(settings.jobs_dir / job_id / "images", names[index])
    return Response(_thumbnail(path, size), media_type="image/jpeg", headers=_IMMUTABLE)


@router.get("/gallery/tiles/{tile_id}/image", response_class=Response,
            responses={200: {"content": {"image/jpeg": {}}}, 404: {}})
def read_tile_image(
    tile_id: Annotated[str, PathParam(pattern=TILE_ID)],
    session: SessionDep,
    caller: CallerDep,  # any caller: with API keys required, not the open internet
    size: Annotated[int, Query(ge=16, le=1024)] = 256,
) -> Response:
    """A gallery tile's satellite image (JPEG, longer side ``size``), as indexed."""
    row = session.query(GalleryTile.source_path).filter_by(tile_id=tile_id).first()
    if row is None:
        raise HTTPException(404, f"no gallery tile {tile_id}")
    path = Path(row[0])
    if not path.is_file():
        raise HTTPException(404, f"tile {tile_id}: its image {path.name} is gone")
    return Response(_thumbnail(path, size), media_type="image/jpeg", headers=_IMMUTABLE)
