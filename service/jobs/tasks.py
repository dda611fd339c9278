"""Celery tasks: each is one call into :mod:`service.jobs.runner`. The API sends them by name
(the functions carry ``_task`` so that each action has one verb per layer).

All are acks_late with reject_on_worker_lost (set app-wide in service.jobs.celery_app): a message is
acknowledged only after its job reached a terminal state in SQL, so a crash redelivers it, and
the runner's claim makes the redelivery harmless.
"""

from __future__ import annotations

from celery import group, shared_task

from service.jobs import (
    TASK_EVALUATE_SCENE,
    TASK_INDEX_GALLERY,
    TASK_LOCALIZE,
    TASK_PLAN_EVALUATION,
    TASK_REMOVE_TILES,
    job_logging,
)
from service.jobs import runner as job_runner
from service.jobs import threads as _threads  # noqa: F401 - connects worker_process_init

# Loaded by workers only (autodiscovery; the API sends by name and never imports this): their
# signal handlers (threads per job process, the job's name on every log line) come with it.
job_logging.install_job_log_context()


@shared_task(name=TASK_LOCALIZE)
def localize_task(job_id: str) -> str:
    return job_runner.run_job(job_id)


@shared_task(name=TASK_INDEX_GALLERY)
def index_gallery_task(job_id: str) -> str:
    return job_runner.run_job(job_id)


@shared_task(name=TASK_REMOVE_TILES)
def remove_tiles_task(job_id: str) -> str:
    return job_runner.run_job(job_id)


@shared_task(name=TASK_PLAN_EVALUATION)
def plan_evaluation_task(evaluation_id: str) -> int:
    # Fan-out without a chord: each scene task stores its own row and the last one to finish
    # closes the evaluation, so no result backend is needed.
    return len(job_runner.plan_evaluation(evaluation_id, dispatch=_send_scenes))


def _send_scenes(scene_pks: list[int]) -> None:
    group(evaluate_scene_task.s(pk) for pk in scene_pks).apply_async()


@shared_task(name=TASK_EVALUATE_SCENE)
def evaluate_scene_task(scene_pk: int) -> str:
    state = job_runner.run_scene(scene_pk)
    if state == "retry":  # its first failure: pending again, run once more
        _send_scenes([scene_pk])
    return state
