"""Crash recovery without the broker's visibility timeout: every kind of work a worker claims
(jobs, evaluation scenes, the planning of an evaluation) is released in SQL when its worker
stopped beating and re-sent; work whose message the broker lost (never claimed, the queue
empty) is re-sent too."""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

from celery import Celery

from service.config import Settings
from service.crud.evaluations import release_stale_scenes
from service.crud.jobs import release_stale_jobs
from service.crud.orphans import Orphans, orphaned_work
from service.crud.planning import release_stale_planning
from service.db import session_scope
from service.jobs import TASK_EVALUATE_SCENE, TASK_PLAN_EVALUATION
from service.jobs.celery_app import TASK_FOR_KIND, queue_depth
from service.jobs.runner import LOST_AFTER, MAX_ATTEMPTS, STALE_AFTER
from service.models.base import utcnow

log = logging.getLogger(__name__)

REAP_EVERY_S = 5.0


@dataclass
class Reaped:
    """What one pass re-sent: released from dead workers, and lost by the broker."""

    stale: Orphans
    lost: Orphans


def queue_is_empty(app: Celery, queue: str) -> bool:
    """No message waits in ``queue`` (a passive declare asks the broker); False when it
    cannot tell, so that nothing is re-sent on a guess."""
    try:
        return queue_depth(app, queue) == 0
    except Exception:
        log.warning("queue %s: depth unknown, lost messages not looked for", queue,
                    exc_info=True)
        return False


def _send(app: Celery, queue: str, work: Orphans, why: str) -> None:
    for job_id, kind in work.jobs:
        log.warning("job %s: %s, re-sending", job_id, why)
        app.send_task(TASK_FOR_KIND[kind], args=[job_id], queue=queue)
    for pk in work.scenes:
        log.warning("evaluation scene %d: %s, re-sending", pk, why)
        app.send_task(TASK_EVALUATE_SCENE, args=[pk], queue=queue)
    for ev_id in work.plans:
        log.warning("evaluation %s (planning): %s, re-sending", ev_id, why)
        app.send_task(TASK_PLAN_EVALUATION, args=[ev_id], queue=queue)


def reap_once(app: Celery, settings: Settings, queue: str) -> Reaped:
    """One pass. Released work is committed before it is sent: a send that fails leaves it
    unclaimed and unsent, which a later pass finds as lost and sends."""
    url = settings.resolved_database_url
    with session_scope(url) as s:
        stale = Orphans(
            jobs=release_stale_jobs(session=s, stale_after=STALE_AFTER),
            scenes=release_stale_scenes(session=s, stale_after=STALE_AFTER,
                                        max_attempts=MAX_ATTEMPTS),
            plans=release_stale_planning(session=s, stale_after=STALE_AFTER,
                                         max_attempts=MAX_ATTEMPTS))
    _send(app, queue, stale, "worker stopped beating")
    lost = Orphans()
    if not stale and queue_is_empty(app, queue):
        with session_scope(url) as s:
            lost = orphaned_work(session=s, sent_before=utcnow() - LOST_AFTER)
        _send(app, queue, lost, "its message was lost (never claimed, queue empty)")
    return Reaped(stale, lost)


def start_reaper(app: Celery, settings: Settings, queue: str) -> threading.Event:
    """In a worker's main process: a pass every REAP_EVERY_S. Returns the event that stops
    it."""
    stop = threading.Event()

    def loop() -> None:
        while not stop.wait(REAP_EVERY_S):
            try:
                reap_once(app, settings, queue)
            except Exception:
                log.warning("reaper pass failed", exc_info=True)

    threading.Thread(target=loop, name="geoloc-reaper", daemon=True).start()
    return stop
