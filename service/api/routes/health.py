"""/healthz: can this API reach its database and its broker? /metrics: Prometheus text."""

from __future__ import annotations

from fastapi import APIRouter, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from prometheus_client.core import GaugeMetricFamily, SummaryMetricFamily
from sqlalchemy import text

from service.api import schemas
from service.api.deps import QueueDep, SessionDep, TaskQueue
from service.crud import metrics as crud

router = APIRouter(tags=["health"])


def _check(fn) -> str:  # type: ignore[no-untyped-def]
    try:
        fn()
        return "ok"
    except Exception as exc:
        return f"unreachable: {type(exc).__name__}: {exc}"


@router.get("/healthz", response_model=schemas.Health,
            responses={503: {"model": schemas.Health, "description": "A dependency is down."}})
def healthz(session: SessionDep, queue: QueueDep, response: Response) -> schemas.Health:
    db = _check(lambda: session.execute(text("SELECT 1")))
    broker = _check(queue.ping_broker)
    ok = db == "ok" and broker == "ok"
    response.status_code = 200 if ok else 503
    return schemas.Health(status="ok" if ok else "degraded", database=db, broker=broker)


class _Collector:
    """Reads everything at scrape time: jobs per state, stage durations, queue depth."""

    def __init__(self, session: SessionDep, queue: TaskQueue) -> None:
        self.session, self.queue = session, queue

    def collect(self):  # type: ignore[no-untyped-def]
        jobs = GaugeMetricFamily("geoloc_jobs", "Stored jobs by kind and state.",
                                 labels=["kind", "state"])
        counts = crud.jobs_by_state(session=self.session)
        kinds = {k for k, _ in counts} or {"localize"}
        for kind in sorted(kinds):
            for state in crud.ALL_STATES:
                jobs.add_metric([kind, state], counts.get((kind, state), 0))
        yield jobs
        stages = SummaryMetricFamily(
            "geoloc_stage_duration_seconds",
            f"Seconds per pipeline stage, over the latest {crud.STAGE_WINDOW} finished stages "
            "of the stored jobs.", labels=["stage"])
        for stage, (n, total) in sorted(crud.stage_durations(session=self.session).items()):
            stages.add_metric([stage], count_value=n, sum_value=total)
        yield stages
        up = GaugeMetricFamily("geoloc_broker_up", "1 when the broker answered this scrape.")
        depth = GaugeMetricFamily("geoloc_queue_depth", "Tasks waiting in the job queue.",
                                  labels=["queue"])
        try:
            depth.add_metric([self.queue.app.conf.task_default_queue], self.queue.queue_depth())
            up.add_metric([], 1)
        except Exception:
            up.add_metric([], 0)
        yield up
        yield depth


@router.get("/metrics", response_class=Response, responses={
    200: {"content": {CONTENT_TYPE_LATEST.split(";")[0]: {}},
          "description": "Prometheus text exposition format."}})
def metrics(session: SessionDep, queue: QueueDep) -> Response:
    """Jobs by state, stage durations and queue depth, for Prometheus to scrape."""
    registry = CollectorRegistry(auto_describe=False)
    registry.register(_Collector(session, queue))  # type: ignore[arg-type]
    return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)
