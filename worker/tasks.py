"""Celery tasks: each is one call into :mod:`worker.job_runner`. The API sends them by name.

All are acks_late with reject_on_worker_lost (set app-wide in worker.celery_app): a message is
acknowledged only after its job reached a terminal state in SQL, so a crash redelivers it, and
the runner's claim makes the redelivery harmless.
"""

from __future__ import annotations

from celery import group, shared_task

from worker import job_runner


@shared_task(name="geoloc.localize")
def localize(job_id: str) -> str:
    return job_runner.run_job(job_id)


@shared_task(name="geoloc.index_gallery")
def index_gallery(job_id: str) -> str:
    return job_runner.run_job(job_id)


@shared_task(name="geoloc.remove_tiles")
def remove_tiles(job_id: str) -> str:
    return job_runner.run_job(job_id)


@shared_task(name="geoloc.plan_evaluation")
def plan_evaluation(evaluation_id: str) -> int:
    # Fan-out without a chord: each scene task stores its own row and the last one to finish
    # closes the evaluation, so no result backend is needed.
    todo = job_runner.plan_evaluation(evaluation_id)
    if todo:
        group(evaluate_scene.s(pk) for pk in todo).apply_async()
    return len(todo)


@shared_task(name="geoloc.evaluate_scene")
def evaluate_scene(scene_pk: int) -> str:
    return job_runner.run_scene(scene_pk)
