"""/evaluations: batch evaluation of a benchmark dataset through the queue."""

from __future__ import annotations

from pathlib import Path as FsPath
from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Request, Response

from service.api import schemas
from service.api.deps import AdminDep, QueueDep, SessionDep, SettingsDep
from service.api.evaluation_summary import summarize
from service.config import Settings
from service.crud import evaluations as crud
from service.jobs import TASK_PLAN_EVALUATION

_AUTH = {401: {"description": "No bearer token."},
         403: {"description": "Wrong token, admin routes disabled, or no GEOLOC_DATASETS_DIR."}}
# Admin only: an evaluation reads a server folder and queues a run per scene.
router = APIRouter(prefix="/evaluations", tags=["evaluations"], dependencies=[AdminDep],
                   responses=_AUTH)


def dataset_under_root(settings: Settings, dataset_path: str) -> str:
    """The dataset folder, resolved, if it lies under GEOLOC_DATASETS_DIR (relative paths are
    taken from there). The answer never says whether a folder exists: the worker that plans
    the evaluation reports that, in the evaluation's stored error."""
    if settings.datasets_dir is None:
        raise HTTPException(403, "evaluations are disabled: GEOLOC_DATASETS_DIR is not set")
    if "\x00" in dataset_path:
        raise HTTPException(422, "dataset_path must not contain NUL")
    root = settings.datasets_dir.resolve()
    path = FsPath(dataset_path)
    try:
        # A lone surrogate (JSON "\ud800") is no file name; one that maps to a raw byte
        # ("\udc80"), or a link to a raw-byte name, cannot be stored as text.
        resolved = (path if path.is_absolute() else root / path).resolve()
        str(resolved).encode("utf-8")
    except UnicodeError as exc:
        raise HTTPException(422, "dataset_path must be UTF-8 text") from exc
    except (RuntimeError, OSError) as exc:  # 3.11 reports a symbolic link loop as RuntimeError
        raise HTTPException(422, "dataset_path cannot be resolved (a symbolic link loop?)") from exc
    if not resolved.is_relative_to(root) or resolved == root:
        raise HTTPException(422, "dataset_path must name a folder inside the datasets folder "
                                 "(GEOLOC_DATASETS_DIR), e.g. 'university1652'")
    return str(resolved)


@router.post("", status_code=202, response_model=schemas.EvaluationPublic,
             responses={200: {"description": "Same run posted again: resumed, finished scenes "
                                             "are skipped."}, 503: {}})
def create_evaluation(body: schemas.EvaluationCreate, request: Request, session: SessionDep,
                      settings: SettingsDep, queue: QueueDep,
                      response: Response) -> schemas.EvaluationPublic:
    """Evaluate every scene of a University-1652 or SUES-200 folder (a path the workers can
    read, under GEOLOC_DATASETS_DIR). A worker enumerates the scenes and fans them out, one
    task per scene."""
    dataset_path = dataset_under_root(settings, body.dataset_path)
    options = body.options.model_dump(exclude_none=True)
    if body.heights:
        options["heights"] = sorted(set(body.heights))
    ev, created = crud.get_or_create_evaluation(session=session, dataset_path=dataset_path,
                                                layout=body.layout, options=options)
    session.commit()
    try:
        queue.send(TASK_PLAN_EVALUATION, ev.id)
    except Exception as exc:
        raise HTTPException(503, f"could not queue the evaluation: {exc}") from exc
    if not created:
        response.status_code = 200
    return _public(session, ev.id)


@router.get("/{evaluation_id}", response_model=schemas.EvaluationPublic, responses={404: {}})
def read_evaluation(evaluation_id: Annotated[str, Path(max_length=64)],
                    session: SessionDep) -> schemas.EvaluationPublic:
    """Progress (scenes per state) and aggregated metrics of the finished scenes."""
    return _public(session, evaluation_id)


def _public(session: SessionDep, evaluation_id: str) -> schemas.EvaluationPublic:
    ev = crud.get_evaluation(session=session, evaluation_id=evaluation_id, with_scenes=True)
    if ev is None:
        raise HTTPException(404, f"no evaluation {evaluation_id}")
    return schemas.EvaluationPublic(
        id=ev.id, dataset_path=ev.dataset_path, layout=ev.layout, options=ev.options,
        state=ev.state, error=ev.error, created_at=ev.created_at, finished_at=ev.finished_at,
        **summarize(ev),
        scene_results=[schemas.EvaluationSceneResult.model_validate(s) for s in ev.scenes])
