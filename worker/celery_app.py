"""The Celery application. Tasks live in :mod:`worker.tasks` and are one call into the pipeline."""

from __future__ import annotations

from celery import Celery

from service.config import Settings, get_settings

# Longest expected job (SfM + splat training + refinement of a 54-view scene on 2 cores) is well
# under 2 h; the broker must not hand an unacknowledged job to another worker before that.
VISIBILITY_TIMEOUT_S = 6 * 3600


def make_celery(settings: Settings | None = None) -> Celery:
    settings = settings or get_settings()
    if settings.broker_url is None:
        settings.data_dir.mkdir(parents=True, exist_ok=True)
    app = Celery("geoloc", broker=settings.resolved_broker_url)
    app.conf.update(
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        worker_concurrency=1,  # splat training is CPU-bound: one job per worker process
        broker_transport_options={"visibility_timeout": VISIBILITY_TIMEOUT_S},
        broker_connection_retry_on_startup=True,
        task_serializer="json",
        accept_content=["json"],
        result_backend=None,
        task_ignore_result=True,
    )
    app.autodiscover_tasks(["worker"], related_name="tasks", force=False)
    return app
