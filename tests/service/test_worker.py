"""Real Celery worker processes (no eager mode): Redis + PostgreSQL, the embedded default, and
the crash-safety of the claim: duplicate deliveries, dead workers, re-runs."""

from __future__ import annotations

import time
from collections.abc import Iterator
from datetime import timedelta
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select, update
from svc_helpers import good_zip, image_bytes, tiny_town, wait_for

from service.api.deps import TaskQueue
from service.api.main import create_app
from service.config import Settings
from service.crud import jobs as crud
from service.db import session_scope, upgrade_database
from service.jobs.celery_app import make_celery
from service.jobs.runner import STALE_AFTER, run_job
from service.models.jobs import Job, JobEvent, JobResult

pytestmark = pytest.mark.services


def _client(s: Settings, queue: str) -> TestClient:
    return TestClient(create_app(s, TaskQueue(make_celery(s, queue=queue))))


@pytest.fixture(scope="module")
def town(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, bytes]:
    """A tiny synthetic town: its gallery folder and one drone scene as an upload zip."""
    return tiny_town(tmp_path_factory.mktemp("town"))


# Small enough for CI: SfM on 20 views, a short splat fit, one refinement iteration.
JOB_OPTIONS = '{"views": 20, "iterations": 1, "splat_iterations": 60}'


def _index(s: Settings, town: tuple[Path, bytes]) -> None:
    from service.jobs.gallery import index_gallery

    index_gallery(town[0], "university1652", settings=s)


def _post(c: TestClient, town: tuple[Path, bytes] | None = None) -> str:
    body = good_zip() if town is None else town[1]
    r = c.post(
        "/jobs",
        files={"file": ("s.zip", body, "application/zip")},
        data={"options": JOB_OPTIONS} if town is not None else None,
    )
    assert r.status_code == 202, r.text
    return r.json()["id"]


def _assert_finished_honestly(job: dict) -> None:
    assert job["state"] == "succeeded", job
    assert job["result"]["ranking"]
    assert job["attempts"] == 1


@pytest.fixture
def redis_pg_settings(tmp_path: Path, fresh_pg_url: str, redis_url: str) -> Settings:
    s = Settings(data_dir=tmp_path / "data", database_url=fresh_pg_url, broker_url=redis_url)
    upgrade_database(s.resolved_database_url)
    return s


@pytest.mark.slow
def test_job_through_a_worker_on_redis_and_postgresql(
    redis_pg_settings: Settings, queue_name: str, start_worker, town
) -> None:  # type: ignore[no-untyped-def]
    _index(redis_pg_settings, town)
    start_worker(redis_pg_settings, queue_name)
    with _client(redis_pg_settings, queue_name) as c:
        assert c.get("/healthz").json()["status"] == "ok"
        job = wait_for(c, _post(c, town), ("succeeded", "failed"), timeout=600)
        _assert_finished_honestly(job)


@pytest.mark.slow
def test_job_through_a_worker_on_the_embedded_default(
    tmp_path: Path, queue_name: str, start_worker, town
) -> None:  # type: ignore[no-untyped-def]
    s = Settings(data_dir=tmp_path / "data")  # SQLite DB + kombu SQL transport on SQLite
    assert s.resolved_broker_url.startswith("sqla+sqlite:///")
    upgrade_database(s.resolved_database_url)
    _index(s, town)
    start_worker(s, queue_name)
    with _client(s, queue_name) as c:
        ids = [_post(c, town) for _ in range(2)]
        for job_id in ids:
            _assert_finished_honestly(
                wait_for(c, job_id, ("succeeded", "failed"), timeout=600))


# --- the claim, on SQLite and PostgreSQL (plain functions, as the tasks call them) ----------


@pytest.fixture
def queued_job(settings: Settings) -> Iterator[str]:
    with session_scope(settings.resolved_database_url) as s:
        crud.create_job(session=s, job_id="j1", kind="localize", options={})
    yield "j1"


def _claim(url: str, job_id: str = "j1") -> crud.Claim | None:
    with session_scope(url) as s:
        return crud.claim_job(session=s, job_id=job_id, worker="w", stale_after=STALE_AFTER,
                              max_attempts=3)


def _age_heartbeat(url: str, job_id: str = "j1") -> None:
    from service.models.base import utcnow

    with session_scope(url) as s:
        s.execute(update(Job).where(Job.id == job_id)
                  .values(heartbeat_at=utcnow() - STALE_AFTER - timedelta(seconds=1)))


def _finish(url: str, claim: crud.Claim) -> None:
    with session_scope(url) as s:
        crud.finish_job(session=s, claim=claim, renders={0: image_bytes(".png")},
                        result=JobResult(mode="m", payload={}, artefacts={}))


def test_duplicate_delivery_of_a_live_job_is_skipped(settings: Settings, queued_job: str) -> None:
    url = settings.resolved_database_url
    assert _claim(url) is not None
    assert _claim(url) is None  # a second delivery while the first attempt beats
    assert run_job(queued_job, settings) == "skipped"


def test_dead_worker_is_reclaimed_and_result_stored_once(settings: Settings,
                                                         queued_job: str) -> None:
    url = settings.resolved_database_url
    first = _claim(url)
    assert first is not None
    with session_scope(url) as s:
        crud.record_progress(session=s, claim=first, stage="training", fraction=0.3, detail={})
    _age_heartbeat(url)  # the worker died: no more beats
    with session_scope(url) as s:
        assert crud.release_stale_jobs(session=s, stale_after=STALE_AFTER) == [("j1", "localize")]
        assert crud.release_stale_jobs(session=s, stale_after=STALE_AFTER) == []  # re-sent once
    second = _claim(url)
    assert second is not None and second.attempt == 2
    with pytest.raises(crud.ClaimLost):  # the old attempt, if it was only slow, is fenced off
        _finish(url, first)
    _finish(url, second)
    with pytest.raises(crud.ClaimLost):  # a repeated finish (redelivery) adds nothing
        _finish(url, second)
    assert _claim(url) is None  # finished: never runs again
    with session_scope(url) as s:
        assert s.scalar(select(func.count()).select_from(JobResult)) == 1
        job = s.get(Job, "j1")
        assert job is not None and job.state == "succeeded" and job.attempts == 2
        open_events = s.scalar(select(func.count()).select_from(JobEvent)
                               .where(JobEvent.finished_at.is_(None)))
        assert open_events == 0


def test_job_that_kills_its_worker_every_time_is_failed(settings: Settings,
                                                        queued_job: str) -> None:
    url = settings.resolved_database_url
    for _ in range(3):
        assert _claim(url) is not None
        _age_heartbeat(url)
        with session_scope(url) as s:
            crud.release_stale_jobs(session=s, stale_after=STALE_AFTER)
    assert _claim(url) is None
    with session_scope(url) as s:
        job = s.get(Job, "j1")
        assert job is not None and job.state == "failed" and "3 attempts" in (job.error or "")


def test_cancel_stops_a_running_attempt_at_its_next_stage(settings: Settings,
                                                          queued_job: str) -> None:
    url = settings.resolved_database_url
    claim = _claim(url)
    assert claim is not None
    with session_scope(url) as s:
        assert crud.cancel_job(session=s, job_id="j1")
    with pytest.raises(crud.ClaimLost) as lost, session_scope(url) as s:
        crud.record_progress(session=s, claim=claim, stage="training", fraction=0.5, detail={})
    assert lost.value.state == "cancelled"


def test_runner_fails_a_job_with_the_stage_reason(settings: Settings, queued_job: str) -> None:
    """A localize job on the given settings' gallery (empty here) fails with the pipeline's own
    sentence and where it was raised, not a traceback and not another data folder's gallery."""
    assert run_job(queued_job, settings) == "failed"
    with session_scope(settings.resolved_database_url) as s:
        job = s.get(Job, "j1")
        assert job is not None and job.error is not None
        assert job.error.startswith("PipelineError: the satellite gallery is empty"), job.error
        assert "(at pipeline.py:" in job.error


# --- fault: SIGKILL the worker mid-job, a new worker finishes it exactly once ---------------


@pytest.mark.slow
def test_sigkilled_worker_job_finishes_exactly_once(
    redis_pg_settings: Settings, queue_name: str, start_worker, town
) -> None:  # type: ignore[no-untyped-def]
    """Needs a job that runs a while: the real localization."""
    s = redis_pg_settings
    _index(s, town)
    w1 = start_worker(s, queue_name)
    with _client(s, queue_name) as c:
        job_id = _post(c, town)
        running = wait_for(c, job_id, ("reconstructing", "training", "retrieving", "indexing",
                                       "succeeded", "failed"), timeout=60)
        assert running["state"] not in ("succeeded", "failed"), "job too short to kill mid-way"
        w1.kill()
        w1.proc.wait(timeout=10)
        start_worker(s, queue_name)  # its reaper re-sends the job once the heartbeat is stale
        job = wait_for(c, job_id, ("succeeded", "failed"),
                       timeout=STALE_AFTER.total_seconds() + 600)
        assert job["state"] == "succeeded", job
        assert job["attempts"] == 2
        time.sleep(2)
    with session_scope(s.resolved_database_url) as db:
        assert db.scalar(select(func.count()).select_from(JobResult)
                         .where(JobResult.job_id == job_id)) == 1


def test_index_gallery_job_runs_and_reports(settings: Settings, town) -> None:  # type: ignore[no-untyped-def]
    """The admin re-index job, as the task calls it: a real index of the town's gallery."""
    from service.models.jobs import KIND_INDEX_GALLERY

    with session_scope(settings.resolved_database_url) as s:
        crud.create_job(session=s, job_id="ix", kind=KIND_INDEX_GALLERY,
                        options={"path": str(town[0]), "layout": "university1652"})
    assert run_job("ix", settings) == "succeeded"
    with session_scope(settings.resolved_database_url) as s:
        result = s.scalar(select(JobResult).where(JobResult.job_id == "ix"))
        assert result is not None
        assert result.payload["tiles"] == 6 and result.payload["added"] == 6
    assert run_job("ix", settings) == "skipped"  # finished jobs never run again


def test_evaluation_heights_do_not_reach_the_pipeline() -> None:
    # POST /evaluations stores `heights` beside the pipeline options; a scene must not see it.
    from service.jobs.runner import scene_options
    from worker.pipeline import PipelineConfig

    opts = {"heights": [150, 300], "views": 20, "preset": "paper"}
    with pytest.raises(ValueError, match="heights"):
        PipelineConfig.from_options(opts)
    assert PipelineConfig.from_options(scene_options(opts)).views == 20
