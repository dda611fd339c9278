"""The Celery application. Tasks live in :mod:`service.jobs.tasks`, one call into the runner.

The API builds the same app only to *send* tasks by name; it never imports
:mod:`service.jobs.tasks` (autodiscovery runs when a worker starts, not when the app is made).
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
from collections.abc import Iterator
from typing import Any

from celery import Celery
from celery.signals import task_postrun, task_prerun, worker_process_init

from service.config import Settings, get_settings
from service.db import SQLITE_BUSY_TIMEOUT_S
from service.jobs import (
    DEFAULT_QUEUE,
    TASK_EVALUATE_SCENE,
    TASK_INDEX_GALLERY,
    TASK_LOCALIZE,
    TASK_REMOVE_TILES,
    TASK_SUBJECT,
    WORKER_CONCURRENCY,
)
from service.models.jobs import KIND_INDEX_GALLERY, KIND_LOCALIZE, KIND_REMOVE_TILES

log = logging.getLogger(__name__)

# Longest expected job (SfM + splat training + refinement of a 54-view scene on 2 cores) is well
# under 2 h; the broker must not hand an unacknowledged job to another worker before that. Crash
# recovery does not wait for it: the SQL heartbeat reaper (service.jobs.runner) re-sends sooner.
VISIBILITY_TIMEOUT_S = 6 * 3600
REAP_EVERY_S = 5.0
# The task that runs each job kind: the API submits and the reaper re-sends by it.
TASK_FOR_KIND = {
    KIND_LOCALIZE: TASK_LOCALIZE,
    KIND_INDEX_GALLERY: TASK_INDEX_GALLERY,
    KIND_REMOVE_TILES: TASK_REMOVE_TILES,
}


def make_celery(settings: Settings | None = None, queue: str = DEFAULT_QUEUE) -> Celery:
    settings = settings or get_settings()
    if settings.broker_url is None:
        settings.data_dir.mkdir(parents=True, exist_ok=True)
    broker = settings.resolved_broker_url
    if broker.startswith("sqla+"):
        # kombu's SQL transport hands its options to create_engine and has no visibility
        # timeout (an unacked message is restored only at a clean shutdown; the reaper covers
        # crashes). SQLite is shared by API and workers: wait for its lock instead of failing.
        transport_options: dict[str, object] = {
            "connect_args": {"timeout": SQLITE_BUSY_TIMEOUT_S}}
    else:
        transport_options = {"visibility_timeout": VISIBILITY_TIMEOUT_S}
    app = Celery("geoloc", broker=broker, set_as_current=False)
    app.conf.update(
        task_default_queue=queue,
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        worker_concurrency=WORKER_CONCURRENCY,
        broker_transport_options=transport_options,
        broker_connection_retry_on_startup=True,
        task_serializer="json",
        accept_content=["json"],
        result_backend=None,
        task_ignore_result=True,
        worker_hijack_root_logger=False,
        # A job past the soft limit gets SoftTimeLimitExceeded (the runner fails it with that
        # reason); past the hard limit its process is killed and the job re-run or failed.
        task_soft_time_limit=settings.task_soft_time_limit_s,
        task_time_limit=settings.task_time_limit_s,
        # Events for Flower (`celery flower`, a compose service) and `celery events`.
        worker_send_task_events=True,
        task_send_sent_event=True,
    )
    if settings.task_time_limit_s >= VISIBILITY_TIMEOUT_S:
        raise ValueError(f"task_time_limit_s must stay below the broker's visibility timeout "
                         f"({VISIBILITY_TIMEOUT_S} s)")
    install_job_log_context()
    app.autodiscover_tasks(["service.jobs"], related_name="tasks", force=False)
    return app


# --- threads: the cores of a host shared among the worker processes on it --------------------

# Read when each library starts its pool; set before any of them is imported in a job process.
THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")


def threads_per_worker(workers_on_host: int, cores: int | None = None) -> int:
    """Threads each of ``workers_on_host`` worker processes may use: cores // workers, >= 1.
    Two workers on 2 cores with 2 threads each would oversubscribe the machine (bench/
    evaluate_throughput.py measures it)."""
    if workers_on_host < 1:
        raise ValueError(f"workers_on_host must be >= 1, got {workers_on_host}")
    return max(1, (cores or os.cpu_count() or 1) // workers_on_host)


def set_worker_threads(threads: int) -> None:
    """Give the job processes this worker forks ``threads`` threads each: the environment their
    thread pools read on start (numba, OpenMP: pycolmap, torch), and torch and OpenCV set again
    once each job process starts (worker_process_init). Call it before those are imported."""
    for var in THREAD_ENV:
        os.environ[var] = str(threads)
    os.environ["GEOLOC_WORKER_THREADS"] = str(threads)


def worker_threads() -> int | None:
    """This worker process's share of the cores (``set_worker_threads``), None outside one."""
    raw = os.environ.get("GEOLOC_WORKER_THREADS")
    return int(raw) if raw else None


@worker_process_init.connect
def _apply_threads(**_: Any) -> None:
    threads = worker_threads()
    if threads is None:
        return
    import cv2
    import torch

    # numba takes NUMBA_NUM_THREADS from the environment; numba.set_num_threads here would
    # start its threading layer before worker.splat._jit picks the one that coexists with torch.
    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)


# --- logs: every line logged while a task runs names its job --------------------------------

# One task at a time per worker process (concurrency 1, prefork), so a process-wide value
# covers the job's own threads (heartbeat) too.
_current: str | None = None


@contextlib.contextmanager
def job_logging(subject: str, ident: object) -> Iterator[None]:
    """Prefix every log line of this process with ``[<subject> <ident>]`` while it runs."""
    global _current
    previous, _current = _current, f"[{subject} {ident}]"
    try:
        yield
    finally:
        _current = previous


def install_job_log_context() -> None:
    """A log-record factory that adds ``job`` to every record and prefixes its message."""
    old = logging.getLogRecordFactory()
    if getattr(old, "_geoloc_job", False):
        return

    def factory(*args: Any, **kwargs: Any) -> logging.LogRecord:
        record = old(*args, **kwargs)
        record.job = _current or "-"
        if _current and isinstance(record.msg, str) and not record.msg.startswith(_current):
            record.msg = f"{_current} {record.msg}"
        return record

    factory._geoloc_job = True  # type: ignore[attr-defined]
    logging.setLogRecordFactory(factory)


_open_contexts: dict[str, contextlib.ExitStack] = {}


@task_prerun.connect
def _task_started(task_id: str | None = None, task: Any = None, args: Any = None,
                  **_: Any) -> None:
    subject = TASK_SUBJECT.get(getattr(task, "name", ""))
    if subject and args and task_id:
        stack = contextlib.ExitStack()
        stack.enter_context(job_logging(subject, args[0]))
        _open_contexts[task_id] = stack


@task_postrun.connect
def _task_finished(task_id: str | None = None, **_: Any) -> None:
    stack = _open_contexts.pop(task_id or "", None)
    if stack is not None:
        stack.close()


def start_reaper(app: Celery, settings: Settings, queue: str) -> threading.Event:
    """In a worker's main process: every REAP_EVERY_S, release the jobs and evaluation scenes
    whose worker stopped beating and re-send them. Returns the event that stops it."""
    from service.crud.evaluations import release_stale_scenes
    from service.crud.jobs import release_stale_jobs
    from service.db import session_scope
    from service.jobs.runner import MAX_ATTEMPTS, STALE_AFTER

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
