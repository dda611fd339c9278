"""An evaluation scene whose worker died is running again within a minute, not after the broker's
visibility timeout (hours): the reaper covers scenes as it covers jobs."""

from __future__ import annotations

import json
import time
from datetime import timedelta
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select, update
from svc_helpers import tiny_town

from service.api.deps import TaskQueue
from service.api.main import create_app
from service.config import Settings
from service.crud import evaluations as eval_crud
from service.crud.jobs import ClaimLost, naive_utc
from service.db import session_scope, upgrade_database
from service.jobs.celery_app import make_celery
from service.jobs.reaper import REAP_EVERY_S
from service.jobs.runner import MAX_ATTEMPTS, STALE_AFTER
from service.models.base import utcnow
from service.models.evaluations import Evaluation, EvaluationScene


def _evaluation(url: str) -> tuple[str, int]:
    with session_scope(url) as s:
        ev, _ = eval_crud.get_or_create_evaluation(session=s, dataset_path="/d",
                                                   layout="university1652", options={})
        eval_crud.add_scenes(session=s, evaluation_id=ev.id, scenes=[
            eval_crud.SceneRow("0001", "/d/0001", "0001", {})])
        pk = s.scalar(select(EvaluationScene.id).where(EvaluationScene.evaluation_id == ev.id))
        return ev.id, int(pk)


def _claim(url: str, pk: int) -> eval_crud.SceneClaim | None:
    with session_scope(url) as s:
        return eval_crud.claim_scene(session=s, scene_pk=pk, stale_after=STALE_AFTER)


def _die(url: str, pk: int) -> None:
    """The worker holding the scene stops beating."""
    with session_scope(url) as s:
        s.execute(update(EvaluationScene).where(EvaluationScene.id == pk).values(
            heartbeat_at=utcnow() - STALE_AFTER - timedelta(seconds=1)))


def _release(url: str) -> list[int]:
    with session_scope(url) as s:
        return eval_crud.release_stale_scenes(session=s, stale_after=STALE_AFTER,
                                              max_attempts=MAX_ATTEMPTS)


def test_a_dead_workers_scene_is_released_once_and_the_old_claim_fenced(
    settings: Settings,
) -> None:
    url = settings.resolved_database_url
    ev_id, pk = _evaluation(url)
    first = _claim(url, pk)
    assert first is not None
    assert _release(url) == []  # alive: nothing to do
    _die(url, pk)
    assert _release(url) == [pk]
    assert _release(url) == []  # re-sent once, by one reaper
    second = _claim(url, pk)
    assert second is not None
    with pytest.raises(ClaimLost), session_scope(url) as s:  # the dead attempt, if only slow
        eval_crud.finish_scene(session=s, claim=first, rank=1, ap=1.0, error_m=None, ranking=[])
    with session_scope(url) as s:
        eval_crud.finish_scene(session=s, claim=second, rank=1, ap=1.0, error_m=0.5,
                               ranking=["0001"])
        eval_crud.maybe_finish_evaluation(session=s, evaluation_id=ev_id)
    with session_scope(url) as s:
        sc = s.get(EvaluationScene, pk)
        assert sc is not None and (sc.state, sc.attempts, sc.rank) == ("succeeded", 2, 1)
        assert eval_crud.get_evaluation(session=s, evaluation_id=ev_id).state == "finished"


def test_a_scene_that_kills_every_worker_is_failed_with_the_reason(settings: Settings) -> None:
    url = settings.resolved_database_url
    ev_id, pk = _evaluation(url)
    for attempt in range(1, MAX_ATTEMPTS + 1):
        assert _claim(url, pk) is not None
        _die(url, pk)
        assert _release(url) == ([pk] if attempt < MAX_ATTEMPTS else [])
    with session_scope(url) as s:
        sc = s.get(EvaluationScene, pk)
        assert sc is not None and sc.state == "failed"
        assert f"stopped {MAX_ATTEMPTS} times" in (sc.error or "")
        # No scene left open: the evaluation is closed, not left running.
        assert eval_crud.get_evaluation(session=s, evaluation_id=ev_id).state == "finished"


@pytest.fixture
def redis_pg_settings(tmp_path: Path, fresh_pg_url: str, redis_url: str) -> Settings:
    s = Settings(data_dir=tmp_path / "data", database_url=fresh_pg_url, broker_url=redis_url,
                 admin_token="s3cret", datasets_dir=tmp_path / "datasets")
    upgrade_database(s.resolved_database_url)
    return s


def _scene(url: str) -> EvaluationScene | None:
    with session_scope(url) as s:
        sc = s.scalars(select(EvaluationScene)).one_or_none()
        if sc is not None:
            s.expunge(sc)
        return sc


@pytest.mark.slow
def test_sigkilled_worker_scene_runs_again_within_a_minute(
    redis_pg_settings: Settings, queue_name: str, start_worker
) -> None:  # type: ignore[no-untyped-def]
    from service.jobs.gallery import index_gallery

    s = redis_pg_settings
    url = s.resolved_database_url
    assert s.datasets_dir is not None
    gallery_dir, _ = tiny_town(s.datasets_dir / "town")
    index_gallery(gallery_dir, "university1652", settings=s)
    w1 = start_worker(s, queue_name)
    admin = {"Authorization": "Bearer s3cret"}
    body = {"dataset_path": "town/test", "layout": "university1652",
            "options": {"views": 20, "iterations": 1, "splat_iterations": 60}}
    with TestClient(create_app(s, TaskQueue(make_celery(s, queue=queue_name)))) as c:
        r = c.post("/evaluations", json=body, headers=admin)
        assert r.status_code == 202, r.text
        ev_id = r.json()["id"]
        deadline = time.monotonic() + 120
        while (sc := _scene(url)) is None or sc.state != "running":
            assert time.monotonic() < deadline, f"scene never started: {sc and sc.state}"
            time.sleep(0.2)
        time.sleep(3)  # well inside SfM
        assert _scene(url).state == "running", "scene too short to kill mid-way"
        w1.kill()
        w1.proc.wait(timeout=10)
        killed = time.monotonic()
        start_worker(s, queue_name)
        while (sc := _scene(url)).attempts < 2:
            assert time.monotonic() - killed < 60, json.dumps(
                c.get(f"/evaluations/{ev_id}", headers=admin).json())
            time.sleep(0.5)
        restarted = time.monotonic() - killed
        assert restarted < STALE_AFTER.total_seconds() + 2 * REAP_EVERY_S + 30
        deadline = time.monotonic() + 600
        while (sc := _scene(url)).state not in ("succeeded", "failed"):
            assert time.monotonic() < deadline, "re-run scene did not finish"
            time.sleep(1)
        assert sc.state == "succeeded" and sc.attempts == 2, (sc.state, sc.error)
        # the worker stored the true tile's rank at T=0 and T=1, and the re-run's own time
        ranks = sc.iteration_ranks
        assert ranks is not None and 1 <= len(ranks) <= 2, ranks
        assert sc.started_at is not None and sc.finished_at is not None
        assert naive_utc(sc.finished_at) - naive_utc(sc.started_at) < timedelta(
            seconds=time.monotonic() - killed)
        ev = c.get(f"/evaluations/{ev_id}", headers=admin).json()
        assert ev["state"] == "finished", ev
        assert ev["r1_per_iteration"]["scenes"] == 1 and ev["eta"]["seconds"] == 0.0
    with session_scope(url) as db:
        assert db.scalar(select(func.count()).select_from(EvaluationScene)) == 1


def _plan_state(url: str, ev_id: str) -> tuple[str, int, str | None, int]:
    """(state, planner attempts, claim token, scene rows) of the evaluation."""
    with session_scope(url) as s:
        ev = s.get(Evaluation, ev_id)
        assert ev is not None
        rows = s.scalar(select(func.count()).select_from(EvaluationScene)
                        .where(EvaluationScene.evaluation_id == ev_id))
        return ev.state, ev.attempts, ev.claim_token, int(rows or 0)


def _big_dataset(root: Path, n: int) -> None:
    """``n`` scenes of one (empty) view each: listing and storing them takes the planner
    seconds, long enough to kill it mid-way."""
    (root / "gallery_satellite").mkdir(parents=True)
    for i in range(n):
        (root / "query_drone" / f"{i:05d}").mkdir(parents=True)
        (root / "query_drone" / f"{i:05d}" / "v.jpg").write_bytes(b"")


@pytest.mark.slow
def test_sigkilled_planner_is_planning_again_within_a_minute_without_duplicates(
    redis_pg_settings: Settings, queue_name: str, start_worker
) -> None:  # type: ignore[no-untyped-def]
    import redis

    s = redis_pg_settings
    url = s.resolved_database_url
    assert s.datasets_dir is not None and s.broker_url is not None
    n = 8000
    _big_dataset(s.datasets_dir / "big", n)
    w1 = start_worker(s, queue_name)
    admin = {"Authorization": "Bearer s3cret"}
    try:
        with TestClient(create_app(s, TaskQueue(make_celery(s, queue=queue_name)))) as c:
            r = c.post("/evaluations", json={"dataset_path": "big", "layout": "university1652"},
                       headers=admin)
            assert r.status_code == 202, r.text
            ev_id = r.json()["id"]
        deadline = time.monotonic() + 60
        while _plan_state(url, ev_id)[2] is None:  # until the planner holds its claim
            assert time.monotonic() < deadline, "planning never started"
            time.sleep(0.05)
        w1.kill()
        w1.proc.wait(timeout=10)
        killed = time.monotonic()
        state, attempts, _, _ = _plan_state(url, ev_id)
        assert (state, attempts) == ("planning", 1), "planning too short to kill mid-way"
        start_worker(s, queue_name)
        while _plan_state(url, ev_id)[1] < 2:
            assert time.monotonic() - killed < 60, _plan_state(url, ev_id)
            time.sleep(0.5)
        while (st := _plan_state(url, ev_id))[0] == "planning":
            assert time.monotonic() - killed < 240, st
            time.sleep(0.5)
        assert st[0] == "running" and st[1:] == (2, None, n), st
        with session_scope(url) as db:
            distinct = db.scalar(select(func.count(func.distinct(EvaluationScene.scene_id)))
                                 .where(EvaluationScene.evaluation_id == ev_id))
        assert distinct == n
    finally:  # the fan-out's messages, left in the test's queue
        redis.Redis.from_url(s.broker_url).delete(queue_name, f"_kombu.binding.{queue_name}")
