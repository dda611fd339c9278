"""Crash recovery without the broker's visibility timeout: work whose worker stopped beating is
released in SQL and re-sent (jobs and evaluation scenes alike)."""

from __future__ import annotations

import logging
import threading

from celery import Celery

from service.config import Settings
from service.crud.evaluations import release_stale_scenes
from service.crud.jobs import release_stale_jobs
from service.db import session_scope
from service.jobs import TASK_EVALUATE_SCENE
from service.jobs.celery_app import TASK_FOR_KIND
from service.jobs.runner import MAX_ATTEMPTS, STALE_AFTER

log = logging.getLogger(__name__)

REAP_EVERY_S = 5.0


def start_reaper(app: Celery, settings: Settings, queue: str) -> threading.Event:
    """In a worker's main process: every REAP_EVERY_S, release the jobs and evaluation scenes
    whose worker stopped beating and re-send them. Returns the event that stops it."""
    stop = threading.Event()

    def loop() -> None:
        while not stop.wait(REAP_EVERY_S):
            try:
                with session_scope(settings.resolved_database_url) as s:
                    released = release_stale_jobs(session=s, stale_after=STALE_AFTER)
                    scenes = release_stale_scenes(session=s, stale_after=STALE_AFTER,
                                                  max_attempts=MAX_ATTEMPTS)
                for job_id, kind in released:
                    log.warning("job %s: worker stopped beating, re-sending", job_id)
                    app.send_task(TASK_FOR_KIND[kind], args=[job_id], queue=queue)
                for pk in scenes:
                    log.warning("evaluation scene %d: worker stopped beating, re-sending", pk)
                    app.send_task(TASK_EVALUATE_SCENE, args=[pk], queue=queue)
            except Exception:
                log.warning("reaper pass failed", exc_info=True)

    threading.Thread(target=loop, name="geoloc-reaper", daemon=True).start()
    return stop
