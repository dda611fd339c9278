"""Operations: Celery time limits and events, /metrics in Prometheus format, job ids in logs."""

from __future__ import annotations

import logging
import threading
from datetime import timedelta
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families
from pydantic import ValidationError
from svc_helpers import good_zip

from service.config import Settings
from service.crud import jobs as crud
from service.db import session_scope
from service.models.jobs import JobResult


def _post(client: TestClient) -> str:
    r = client.post("/jobs", files={"file": ("s.zip", good_zip(), "application/zip")})
    assert r.status_code == 202, r.text
    return r.json()["id"]


def _samples(text: str) -> dict[tuple[str, tuple], float]:
    out = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


@pytest.mark.services
def test_metrics_report_jobs_stages_and_queue_depth(client: TestClient,
                                                    settings: Settings) -> None:
    done, waiting = _post(client), _post(client)
    url = settings.resolved_database_url
    with session_scope(url) as s:
        claim = crud.claim_job(session=s, job_id=done, worker="t", max_attempts=3,
                               stale_after=timedelta(seconds=20))
    assert claim is not None
    for stage in ("reconstructing", "training"):
        with session_scope(url) as s:
            crud.record_progress(session=s, claim=claim, stage=stage, fraction=0.5, detail={})
    with session_scope(url) as s:
        crud.finish_job(session=s, claim=claim, renders={},
                        result=JobResult(mode="full", payload={}, artefacts={}))
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    m = _samples(r.text)
    assert m[("geoloc_jobs", (("kind", "localize"), ("state", "succeeded")))] == 1
    assert m[("geoloc_jobs", (("kind", "localize"), ("state", "queued")))] == 1
    assert m[("geoloc_jobs", (("kind", "localize"), ("state", "failed")))] == 0
    assert m[("geoloc_stage_duration_seconds_count", (("stage", "reconstructing"),))] == 1
    assert m[("geoloc_stage_duration_seconds_sum", (("stage", "training"),))] >= 0
    assert m[("geoloc_broker_up", ())] == 1
    depth = [v for (name, _), v in m.items() if name == "geoloc_queue_depth"]
    assert depth == [2]  # both jobs sent, no worker took them
    assert waiting


def test_celery_time_limits_and_events_come_from_settings(tmp_path: Path) -> None:
    from service.jobs.celery_app import make_celery

    s = Settings(data_dir=tmp_path, task_soft_time_limit_s=60, task_time_limit_s=90)
    conf = make_celery(s).conf
    assert (conf.task_soft_time_limit, conf.task_time_limit) == (60, 90)
    assert conf.worker_send_task_events and conf.task_send_sent_event
    with pytest.raises(ValidationError, match="TIME_LIMIT"):
        Settings(data_dir=tmp_path, task_soft_time_limit_s=90, task_time_limit_s=60)
    with pytest.raises(ValueError, match="visibility"):
        make_celery(Settings(data_dir=tmp_path, task_time_limit_s=7 * 3600))


def test_every_log_line_of_a_task_names_its_job(tmp_path: Path,
                                                caplog: pytest.LogCaptureFixture) -> None:
    from celery.signals import task_postrun, task_prerun

    from service.jobs.celery_app import make_celery

    app = make_celery(Settings(data_dir=tmp_path))
    import service.jobs.tasks  # noqa: F401 - registers the tasks

    task = app.tasks["geoloc.localize"]
    with caplog.at_level(logging.INFO):
        task_prerun.send(sender=task, task_id="t1", task=task, args=["abc123"], kwargs={})
        logging.getLogger("worker.sfm").info("matching %d pairs", 12)
        t = threading.Thread(target=lambda: logging.getLogger("worker.x").warning("beat"))
        t.start()
        t.join()
        task_postrun.send(sender=task, task_id="t1", task=task, args=["abc123"], kwargs={})
        logging.getLogger("worker.sfm").info("after")
    lines = {r.getMessage(): r for r in caplog.records}
    assert "[job abc123] matching 12 pairs" in lines
    assert "[job abc123] beat" in lines  # the job's own threads too
    assert lines["after"].job == "-"
