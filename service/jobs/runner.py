"""What the Celery tasks run: one job or one evaluation scene, start to finish, state in SQL.

Plain functions (the tasks in :mod:`service.jobs.tasks` are one call into them; tests call them
directly too). This is where stages meet the database: the stages get paths, configs and the
gallery (its tile rows in SQL, :mod:`service.jobs.gallery`); they never see settings or SQL.

Crash safety: a job is claimed with a fresh token and an attempt counter; a heartbeat thread
keeps the claim alive; if the worker dies, the reaper of any live worker releases the claim after
``STALE_AFTER`` and re-sends the job, and the re-run replaces (never duplicates) the result.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict
from datetime import timedelta
from pathlib import Path
from typing import Any

from service.config import Settings, get_settings
from service.crud import evaluations as eval_crud
from service.crud import gallery as gallery_crud
from service.crud import jobs as crud
from service.crud import planning as plan_crud
from service.db import session_scope
from service.jobs import sync as job_io
from service.jobs.gallery import index_gallery, open_gallery
from service.jobs.threads import worker_threads
from service.models.evaluations import EvaluationScene
from service.models.jobs import KIND_INDEX_GALLERY, KIND_LOCALIZE, KIND_REMOVE_TILES, JobResult
from worker.datasets import DatasetError, Scene, open_dataset
from worker.evaluate import scene_record
from worker.images import image_files
from worker.localize.geofix import TileGeoRef
from worker.pipeline import PipelineConfig, localize_scene
from worker.result import LocalizationResult, with_provenance, with_tile_geo

log = logging.getLogger(__name__)

HEARTBEAT_S = 3.0
STALE_AFTER = timedelta(seconds=20)  # ~6 missed heartbeats: the worker is gone
MAX_ATTEMPTS = 3  # a job that kills its worker every time is failed, not retried forever
# Unclaimed this long after its message was sent, with the queue empty: the message was lost.
LOST_AFTER = timedelta(seconds=30)


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


@contextmanager
def _heartbeat(beat: Callable[[], None], lost: threading.Event | None = None) -> Iterator[None]:
    """Call ``beat`` every HEARTBEAT_S in a thread; ``lost`` is set when the claim is gone."""
    stop = threading.Event()

    def loop() -> None:
        while not stop.wait(HEARTBEAT_S):
            try:
                beat()
            except crud.ClaimLost:
                if lost is not None:
                    lost.set()
                return
            except Exception:  # a DB hiccup: the next beat may succeed
                log.warning("heartbeat failed", exc_info=True)

    thread = threading.Thread(target=loop, name="geoloc-heartbeat", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=HEARTBEAT_S + 5)


def run_job(job_id: str, settings: Settings | None = None) -> str:
    """Run one job to a terminal state. Returns that state, or "skipped" when it must not run
    (finished or cancelled already, or owned by a live attempt: a duplicate delivery)."""
    settings = settings or get_settings()
    url = settings.resolved_database_url
    with session_scope(url) as s:
        claim = crud.claim_job(session=s, job_id=job_id, worker=worker_name(),
                               stale_after=STALE_AFTER, max_attempts=MAX_ATTEMPTS)
    if claim is None:
        log.info("job %s: not claimable, skipped", job_id)
        return "skipped"
    log.info("job %s: attempt %d (%s)", job_id, claim.attempt, claim.kind)
    lost = threading.Event()

    def beat() -> None:
        with session_scope(url) as s:
            crud.heartbeat(session=s, claim=claim)

    def progress(stage: str, fraction: float, detail: dict[str, Any] | None = None) -> None:
        # Called by the pipeline between stages and iterations: the cancellation check point.
        if lost.is_set():
            raise crud.ClaimLost("cancelled")
        with session_scope(url) as s:
            crud.record_progress(session=s, claim=claim, stage=stage, fraction=fraction,
                                 detail=dict(detail or {}))

    job_dir = settings.jobs_dir / job_id
    try:
        with _heartbeat(beat, lost):
            # No shared disk needed: the gallery and the job's images come from SQL when this
            # worker's data folder lacks them (service.jobs.sync).
            job_io.sync_gallery(settings)
            if claim.kind == KIND_LOCALIZE:
                job_io.ensure_inputs(settings, job_id)
                result, renders = _localize(job_dir, claim.options, progress, settings)
            elif claim.kind == KIND_INDEX_GALLERY:
                result, renders = _index_job(claim.options, settings, progress), {}
                job_io.publish_gallery(settings)
            elif claim.kind == KIND_REMOVE_TILES:
                result, renders = _remove_tiles(claim.options, settings, progress), {}
                job_io.publish_gallery(settings)
            else:
                raise ValueError(f"unknown job kind {claim.kind!r}")
            with session_scope(url) as s:
                crud.finish_job(session=s, claim=claim, result=result, renders=renders)
        return "succeeded"
    except crud.ClaimLost as exc:
        log.info("job %s: stopped, %s", job_id, exc)
        if exc.state in ("cancelled", None):  # cancelled or deleted: its files go with it
            crud.remove_job_files(jobs_dir=settings.jobs_dir, job_id=job_id)
        return exc.state or "gone"
    except Exception as exc:
        log.exception("job %s failed", job_id)
        with session_scope(url) as s:
            crud.fail_job(session=s, claim=claim, error=_reason(exc))
        return "failed"


def _reason(exc: BaseException) -> str:
    last = traceback.extract_tb(exc.__traceback__)[-1:] if exc.__traceback__ else []
    where = f" (at {Path(last[0].filename).name}:{last[0].lineno})" if last else ""
    return f"{type(exc).__name__}: {exc}{where}"


def _localize(
    job_dir: Path, options: dict[str, Any], progress: Callable[..., None], settings: Settings
) -> tuple[JobResult, dict[int, bytes]]:
    # The job directory is the pipeline's work dir: render paths are relative to it.
    result = localize_scene(
        job_dir / "images", job_dir, PipelineConfig.from_options(options), progress,
        **_gallery_and_extractor(settings),
        device=settings.resolved_device, threads=worker_threads(),
    )
    result = _annotate(result, options, settings)
    renders = {
        it.iteration: (job_dir / it.render_path).read_bytes()
        for it in result.iterations if it.render_path
    }
    top = result.ranking[0] if result.ranking else None
    loc = result.location
    return JobResult(
        mode=result.mode, top_tile_id=top.tile_id if top else None,
        top_score=top.score if top else None, lat=loc.lat if loc else None,
        lon=loc.lon if loc else None, uncertainty_m=loc.uncertainty_m if loc else None,
        payload=result.to_json(), artefacts=_artefacts(job_dir),
    ), renders




def _gallery_and_extractor(settings: Settings) -> dict[str, Any]:
    """The settings' gallery and the extractor that built it (None while it is empty: the
    pipeline says so)."""
    gallery = open_gallery(settings)
    extractor = (gallery.load_extractor(settings.resolved_device, settings.weights)
                 if len(gallery) else None)
    return {"gallery": gallery, "extractor": extractor}


def _annotate(result: LocalizationResult, options: dict[str, Any],
              settings: Settings) -> LocalizationResult:
    """The ranked tiles' coordinates (for the map and GeoJSON) from the gallery table and what
    produced the result (options, extractor, versions); the match pictures are the pipeline's."""
    ids = {t.tile_id for t in result.ranking}
    ids |= {t.tile_id for it in result.iterations for t in it.ranking}
    with session_scope(settings.resolved_database_url) as s:
        rows = list(gallery_crud.tiles_by_id(session=s, tile_ids=ids).values())
        meta = {r.tile_id: (r.lat, r.lon, r.extent_m, r.rotation) for r in rows}
        extractor = next((r.extractor_id for r in rows), None)

    def georef(tile_id: str) -> TileGeoRef | None:
        lat, lon, extent, rotation = meta.get(tile_id, (None,) * 4)
        return TileGeoRef.from_row(lat, lon, extent, rotation)

    cfg = PipelineConfig.from_options(options)
    return with_provenance(with_tile_geo(result, georef), asdict(cfg), extractor)


def _artefacts(job_dir: Path) -> dict[str, str]:
    """Large outputs kept on disk (splats, COLMAP models), as paths relative to the job dir."""
    out: dict[str, str] = {}
    for ply in sorted(job_dir.rglob("*.ply")):
        out[f"splat:{ply.stem}"] = str(ply.relative_to(job_dir))
    for cams in sorted(job_dir.rglob("cameras.bin")):
        out[f"colmap:{cams.parent.name}"] = str(cams.parent.relative_to(job_dir))
    return out


def _index_job(
    options: dict[str, Any], settings: Settings, progress: Callable[..., None]
) -> JobResult:
    progress("indexing", 0.0, {"path": options["path"]})
    csv = options.get("csv")
    summary = index_gallery(Path(options["path"]), options.get("layout"),
                            Path(csv) if csv else None, options.get("extractor"), settings)
    payload = {
        "tiles": summary.total_in_gallery,
        "found": summary.found,
        "added": summary.added,
        "skipped": summary.skipped,
        "failed": summary.failed,
        "issues": [str(i) for i in summary.issues[:100]],
        **options,
    }
    return JobResult(mode="index_gallery", payload=payload, artefacts={})


def _remove_tiles(
    options: dict[str, Any], settings: Settings, progress: Callable[..., None]
) -> JobResult:
    progress("removing", 0.0, {"tiles": len(options["tile_ids"])})
    removed = open_gallery(settings).remove(options["tile_ids"])
    return JobResult(mode="remove_tiles", payload={"removed": removed, **options}, artefacts={})


# --- batch evaluation -------------------------------------------------------------------------


def plan_evaluation(evaluation_id: str, settings: Settings | None = None,
                    dispatch: Callable[[list[int]], None] | None = None) -> list[int]:
    """Enumerate the dataset's scenes into rows (existing rows kept), send the ids of those
    still to run through ``dispatch`` and return them; re-planning a finished or half-done
    evaluation skips finished scenes. The planning is claimed and beats like a job, so a
    planner that dies is re-run by the reaper; a duplicate delivery returns []."""
    settings = settings or get_settings()
    url = settings.resolved_database_url
    with session_scope(url) as s:
        claim = plan_crud.claim_planning(session=s, evaluation_id=evaluation_id,
                                         stale_after=STALE_AFTER, max_attempts=MAX_ATTEMPTS)
    if claim is None:
        log.info("evaluation %s: not plannable now, skipped", evaluation_id)
        return []

    def beat() -> None:
        with session_scope(url) as s:
            plan_crud.planning_heartbeat(session=s, claim=claim)

    try:
        with _heartbeat(beat):
            return _plan(claim, url, dispatch)
    except crud.ClaimLost:
        log.info("evaluation %s: another planner took over", evaluation_id)
        return []


def _plan(claim: plan_crud.PlanClaim, url: str,
          dispatch: Callable[[list[int]], None] | None) -> list[int]:
    try:
        rows = _scene_rows(Path(claim.dataset_path), claim.layout, claim.options)
    except Exception as exc:  # whatever the dataset holds, the evaluation ends with a reason
        error = str(exc) if isinstance(exc, DatasetError | OSError) else _reason(exc)
        with session_scope(url) as s:
            plan_crud.fail_planning(session=s, claim=claim, error=error)
        return []
    with session_scope(url) as s:
        todo = plan_crud.store_plan(session=s, claim=claim, scenes=rows)
    if todo and dispatch is not None:
        dispatch(todo)  # before the claim ends: a planner dying here is re-run, not lost
    with session_scope(url) as s:
        plan_crud.finish_planning(session=s, claim=claim, sent=todo)
    return todo


def _scene_rows(root: Path, layout: str, options: dict[str, Any]) -> list[eval_crud.SceneRow]:
    heights = options.get("heights") or ([None] if layout == "university1652" else [300])
    rows: list[eval_crud.SceneRow] = []
    for height in heights:
        for sc in open_dataset(root, layout, height).scenes:  # type: ignore[arg-type]
            sid = sc.scene_id if height is None else f"{sc.scene_id}/{height}"
            rows.append(_storable(eval_crud.SceneRow(sid, str(sc.images[0].parent),
                                                     sc.true_tile, dict(sc.truth))))
    if not rows:
        raise DatasetError(f"{root}: no scenes found ({layout} layout)")
    return rows


def _storable(row: eval_crud.SceneRow) -> eval_crud.SceneRow:
    """The row, if its ids fit their columns: a folder name may have 255 bytes, a tile id of
    ground_truth.json any length, and PostgreSQL refuses the insert past String(200), which
    left the evaluation planning forever."""
    for what, value, column in (("scene id", row.scene_id, "scene_id"),
                                ("true tile id", row.true_tile_id, "true_tile_id")):
        limit = EvaluationScene.__table__.c[column].type.length
        if len(value) > limit:
            raise DatasetError(f"{what} {value[:40]!r}... has {len(value)} characters, more "
                               f"than the {limit} an evaluation stores")
    return row


EVALUATION_ONLY_OPTIONS = ("heights",)  # which scene sets to plan, not how to localize one


def scene_options(options: dict[str, Any]) -> dict[str, Any]:
    """An evaluation's options as one scene's pipeline options."""
    return {k: v for k, v in options.items() if k not in EVALUATION_ONLY_OPTIONS}


def run_scene(scene_pk: int, settings: Settings | None = None) -> str:
    """Evaluate one scene and store its rank, AP and metric error; skipped if already done.

    The scene is localized by ``worker.pipeline.localize_scene`` and scored by
    ``worker.evaluate.scene_record`` (rank, AP, metric error of the fix), as ``geoloc evaluate``
    does, so the queue and the local harness report the same numbers.
    """
    settings = settings or get_settings()
    url = settings.resolved_database_url
    with session_scope(url) as s:
        claim = eval_crud.claim_scene(session=s, scene_pk=scene_pk, stale_after=STALE_AFTER)
    if claim is None:
        return "skipped"
    def beat() -> None:
        with session_scope(url) as s:
            eval_crud.scene_heartbeat(session=s, claim=claim)

    try:
        with _heartbeat(beat):
            outcome = _evaluate(claim, settings)
        with session_scope(url) as s:
            eval_crud.finish_scene(session=s, claim=claim, **outcome)
        state = "succeeded"
    except crud.ClaimLost:
        return "skipped"
    except Exception as exc:
        log.exception("scene %s failed", claim.scene_id)
        with session_scope(url) as s:
            retry = eval_crud.fail_scene(session=s, claim=claim, error=_reason(exc))
        if retry:
            return "retry"  # pending again: the task re-sends it
        state = "failed"
    with session_scope(url) as s:
        eval_crud.maybe_finish_evaluation(session=s, evaluation_id=claim.evaluation_id)
    return state


def _evaluate(claim: eval_crud.SceneClaim, settings: Settings) -> dict[str, Any]:
    """Localize the scene and score it with the evaluation harness's own per-scene record."""
    images_dir = Path(claim.images_dir)
    images = tuple(image_files(images_dir))
    scene = Scene(claim.scene_id, images, claim.true_tile_id, claim.truth)
    work_dir = settings.data_dir / "evaluations" / claim.evaluation_id / claim.scene_id
    work_dir.mkdir(parents=True, exist_ok=True)
    result = localize_scene(
        images_dir, work_dir, PipelineConfig.from_options(scene_options(claim.options)),
        lambda *_: None,
        **_gallery_and_extractor(settings), device=settings.resolved_device,
        threads=worker_threads(),
    )

    def tile_geo(tile_id: str) -> tuple[float, float] | None:
        with session_scope(settings.resolved_database_url) as s:
            row = gallery_crud.tiles_by_id(session=s, tile_ids=[tile_id]).get(tile_id)
            return None if row is None or row.lat is None else (row.lat, row.lon)

    return scene_outcome(scene_record(scene, result, tile_geo))


def scene_outcome(rec: dict[str, Any]) -> dict[str, Any]:
    """The columns ``finish_scene`` stores, from the harness's per-scene record."""
    return {"rank": rec["rank"], "ap": rec["ap"], "error_m": rec["fix_error_m"],
            "ranking": [tile for tile, _ in rec["ranking"][:10]],
            "iteration_ranks": list(rec["iteration_ranks"])}
