"""``geoloc worker``: migrate the database, then run a Celery worker for the job queue."""

from __future__ import annotations

import os

import click

from service.config import Settings
from service.jobs import DEFAULT_QUEUE, WORKER_CONCURRENCY


def lower_priority(niceness: int, idle: bool) -> None:
    """Lower this process's CPU priority before it starts any thread (threads and the pool's
    child processes inherit it): ``niceness`` steps, or the idle scheduling class."""
    if idle:
        if not hasattr(os, "SCHED_IDLE"):
            raise click.UsageError("--idle needs Linux (SCHED_IDLE); use --nice 19 instead")
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    if niceness:
        os.nice(niceness)


@click.command("worker")
@click.option("--concurrency", default=WORKER_CONCURRENCY, show_default=True,
              type=click.IntRange(1),
              help="Jobs at once; keep 1 (a job uses every core) and run more workers instead.")
@click.option("--queues", default=DEFAULT_QUEUE, show_default=True,
              help="Comma-separated queues to consume; the first also receives re-sent jobs.")
@click.option("--loglevel", default="INFO", show_default=True)
@click.option("--workers-on-host", default=1, show_default=True, type=click.IntRange(1),
              help="Worker processes started on this machine: each uses cores // this many "
                   "threads (torch, numba, OpenMP, OpenCV).")
@click.option("--nice", "niceness", default=0, show_default=True, type=click.IntRange(0, 19),
              help="Lower the worker's CPU priority by this much, e.g. 10 when the API shares "
                   "the machine and status polls must stay fast (bench/service.py).")
@click.option("--idle", is_flag=True,
              help="Run at idle CPU priority (Linux SCHED_IDLE): the worker only gets the CPU "
                   "that the API and the database leave; for a machine that serves both.")
@click.pass_obj
def command(settings: Settings, concurrency: int, queues: str, loglevel: str,
            workers_on_host: int, niceness: int, idle: bool) -> None:
    """Run jobs from the queue (runs `alembic upgrade head` first)."""
    from service.jobs.threads import set_worker_threads, threads_per_worker

    # Before torch, numba or OpenCV is imported here: their pools read the environment once.
    set_worker_threads(threads_per_worker(workers_on_host * concurrency))
    lower_priority(niceness, idle)

    from celery.signals import worker_ready

    from service.db import upgrade_database
    from service.jobs.celery_app import make_celery
    from service.jobs.reaper import start_reaper

    upgrade_database(settings.resolved_database_url)
    first = queues.split(",")[0]
    app = make_celery(settings, queue=first)

    def _reaper(**_: object) -> None:
        start_reaper(app, settings, first)

    worker_ready.connect(_reaper, weak=False)
    app.worker_main([
        "worker", f"--concurrency={concurrency}", "--prefetch-multiplier=1", "-Q", queues,
        f"--loglevel={loglevel}", f"--hostname=geoloc-{os.getpid()}@%h",
        # No gossip/mingle: workers coordinate through SQL, and the embedded broker has no
        # broadcast for them anyway.
        "--without-gossip", "--without-mingle",
    ])
