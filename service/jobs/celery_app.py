"""The Celery application. Tasks live in :mod:`service.jobs.tasks`, one call into the runner.

The API builds the same app only to *send* tasks by name; it never imports
:mod:`service.jobs.tasks` (autodiscovery runs when a worker starts, not when the app is made).
"""

from __future__ import annotations

from celery import Celery

from service.config import Settings, get_settings
from service.db import SQLITE_BUSY_TIMEOUT_S
from service.jobs import (
    DEFAULT_QUEUE,
    TASK_INDEX_GALLERY,
    TASK_LOCALIZE,
    TASK_REMOVE_TILES,
    WORKER_CONCURRENCY,
)
from service.models.jobs import KIND_INDEX_GALLERY, KIND_LOCALIZE, KIND_REMOVE_TILES

# Longest expected job (SfM + splat training + refinement of a 54-view scene on 2 cores) is well
# under 2 h; the broker must not hand an unacknowledged job to another worker before that. Crash
# recovery does not wait for it: the SQL heartbeat reaper (service.jobs.reaper) re-sends sooner.
VISIBILITY_TIMEOUT_S = 6 * 3600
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
    app.autodiscover_tasks(["service.jobs"], related_name="tasks", force=False)
    return app


def queue_depth(app: Celery, queue: str) -> int:
    """Messages waiting in ``queue`` (a passive declare asks the broker). Redis keeps a queue
    as a list, which does not exist while it is empty: kombu's NOT_FOUND then means 0."""
    from amqp.exceptions import ChannelError

    with app.connection_for_write() as conn:
        conn.ensure_connection(max_retries=1, timeout=3)
        try:
            _, count, _ = conn.default_channel.queue_declare(queue=queue, passive=True)
        except ChannelError as exc:
            # kombu's virtual transports give the code as text
            if str(getattr(exc, "reply_code", "")) == "404":
                return 0
            raise
        return int(count or 0)
