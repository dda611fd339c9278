"""Every state a worker claims is released by the reaper (issue #26): the planning of an
evaluation whose planner died, as jobs and scenes already were; work whose message the broker
lost; a scene whose attempt failed with an error (retried once). On SQLite and PostgreSQL (the
``settings`` fixture), with the embedded SQLite broker for the re-sends."""

from __future__ import annotations

from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy import func, select, update

from service.api.deps import TaskQueue
from service.config import Settings
from service.crud import evaluations as eval_crud
from service.crud import jobs as job_crud
from service.crud import planning as plan_crud
from service.crud.jobs import ClaimLost
from service.crud.orphans import orphaned_work
from service.db import session_scope
from service.jobs.celery_app import make_celery
from service.jobs.reaper import reap_once
from service.jobs.runner import LOST_AFTER, MAX_ATTEMPTS, STALE_AFTER, plan_evaluation
from service.models.base import utcnow
from service.models.evaluations import Evaluation, EvaluationScene
from service.models.jobs import Job

LONG_AGO = timedelta(minutes=5)


def _dataset(root: Path, n: int) -> Path:
    """A University-1652 folder of ``n`` scenes (one image file each: planning only lists)."""
    (root / "gallery_satellite").mkdir(parents=True)
    for i in range(n):
        scene = root / "query_drone" / f"{i:04d}"
        scene.mkdir(parents=True)
        (scene / "view.jpg").write_bytes(b"\xff\xd8")
    return root


def _evaluation(url: str, dataset: Path | str = "/d") -> str:
    with session_scope(url) as s:
        ev, _ = eval_crud.get_or_create_evaluation(session=s, dataset_path=str(dataset),
                                                   layout="university1652", options={})
        return ev.id


def _claim_plan(url: str, ev_id: str) -> plan_crud.PlanClaim | None:
    with session_scope(url) as s:
        return plan_crud.claim_planning(session=s, evaluation_id=ev_id, stale_after=STALE_AFTER,
                                        max_attempts=MAX_ATTEMPTS)


def _age(url: str, model: type, key: object, **columns: timedelta) -> None:
    """Move timestamps into the past: the worker stopped beating, the message is old."""
    with session_scope(url) as s:
        s.execute(update(model).where(model.id == key).values(
            **{c: utcnow() - ago for c, ago in columns.items()}))


def _release_plans(url: str) -> list[str]:
    with session_scope(url) as s:
        return plan_crud.release_stale_planning(session=s, stale_after=STALE_AFTER,
                                                max_attempts=MAX_ATTEMPTS)


def _scene_count(url: str, ev_id: str) -> int:
    with session_scope(url) as s:
        return int(s.scalar(select(func.count()).select_from(EvaluationScene)
                            .where(EvaluationScene.evaluation_id == ev_id)) or 0)


def _rows(n: int) -> list[eval_crud.SceneRow]:
    return [eval_crud.SceneRow(f"{i:04d}", f"/d/{i:04d}", f"{i:04d}", {}) for i in range(n)]


def test_a_dead_planner_is_released_once_and_its_claim_fenced(settings: Settings) -> None:
    url = settings.resolved_database_url
    ev_id = _evaluation(url)
    first = _claim_plan(url, ev_id)
    assert first is not None and first.attempt == 1
    assert _claim_plan(url, ev_id) is None  # a duplicate delivery while it beats
    assert _release_plans(url) == []  # alive
    _age(url, Evaluation, ev_id, heartbeat_at=STALE_AFTER + timedelta(seconds=1))
    assert _release_plans(url) == [ev_id]
    assert _release_plans(url) == []  # re-sent by one reaper, once
    second = _claim_plan(url, ev_id)
    assert second is not None and second.attempt == 2
    with pytest.raises(ClaimLost), session_scope(url) as s:  # the old planner, if only slow
        plan_crud.store_plan(session=s, claim=first, scenes=_rows(3))
    assert _scene_count(url, ev_id) == 0  # fenced: it wrote nothing
    with session_scope(url) as s:
        todo = plan_crud.store_plan(session=s, claim=second, scenes=_rows(3))
        plan_crud.finish_planning(session=s, claim=second, sent=todo)
    with session_scope(url) as s:
        ev = s.get(Evaluation, ev_id)
        assert ev is not None and (ev.state, ev.claim_token) == ("running", None)
        assert all(sc.sent_at is not None for sc in ev.scenes)
    assert _scene_count(url, ev_id) == 3


def test_a_planner_dying_after_its_rows_and_fan_out_is_replanned_without_duplicates(
    settings: Settings,
) -> None:
    url = settings.resolved_database_url
    ev_id = _evaluation(url)
    first = _claim_plan(url, ev_id)
    assert first is not None
    with session_scope(url) as s:  # rows stored, scenes sent, then SIGKILL before the end
        assert len(plan_crud.store_plan(session=s, claim=first, scenes=_rows(4))) == 4
    _age(url, Evaluation, ev_id, heartbeat_at=STALE_AFTER + timedelta(seconds=1))
    assert _release_plans(url) == [ev_id]
    second = _claim_plan(url, ev_id)
    assert second is not None
    with session_scope(url) as s:  # the dataset listed again: same scenes
        todo = plan_crud.store_plan(session=s, claim=second, scenes=_rows(4))
        plan_crud.finish_planning(session=s, claim=second, sent=todo)
    assert len(todo) == 4 and _scene_count(url, ev_id) == 4


def test_a_dataset_that_kills_every_planner_fails_the_evaluation(settings: Settings) -> None:
    url = settings.resolved_database_url
    ev_id = _evaluation(url)
    for attempt in range(1, MAX_ATTEMPTS + 1):
        assert _claim_plan(url, ev_id) is not None
        _age(url, Evaluation, ev_id, heartbeat_at=STALE_AFTER + timedelta(seconds=1))
        assert _release_plans(url) == ([ev_id] if attempt < MAX_ATTEMPTS else [])
    with session_scope(url) as s:
        ev = s.get(Evaluation, ev_id)
        assert ev is not None and ev.state == "failed" and ev.claim_token is None
        assert f"planner stopped {MAX_ATTEMPTS} times" in (ev.error or "")
    assert _claim_plan(url, ev_id) is None


def test_planning_twice_adds_no_scene_twice(settings: Settings, tmp_path: Path) -> None:
    url = settings.resolved_database_url
    root = _dataset(tmp_path / "ds", 5)
    ev_id = _evaluation(url, root)
    sent: list[list[int]] = []
    todo = plan_evaluation(ev_id, settings, dispatch=sent.append)
    assert len(todo) == 5 and sent == [todo]
    assert plan_evaluation(ev_id, settings, dispatch=sent.append) == []  # running: no re-plan
    assert _evaluation(url, root) == ev_id  # posted again: planned again, same rows
    assert plan_evaluation(ev_id, settings, dispatch=sent.append) == todo
    assert _scene_count(url, ev_id) == 5
    with session_scope(url) as s:  # a racing planner past the check meets the constraint
        with pytest.raises(Exception, match="(?i)unique"):
            s.add(EvaluationScene(evaluation_id=ev_id, scene_id="0000", images_dir="/x",
                                  true_tile_id="0000", truth={}, state="pending", attempts=0))
            s.flush()
        s.rollback()


def test_work_whose_message_was_lost_is_found_once(settings: Settings) -> None:
    url = settings.resolved_database_url
    with session_scope(url) as s:
        for job_id in ("lost", "fresh", "claimed"):
            job_crud.create_job(session=s, job_id=job_id, kind="localize", options={})
    with session_scope(url) as s:
        job_crud.claim_job(session=s, job_id="claimed", worker="w", stale_after=STALE_AFTER,
                           max_attempts=MAX_ATTEMPTS)
    for job_id in ("lost", "claimed"):
        _age(url, Job, job_id, created_at=LONG_AGO)
    planned = _evaluation(url, "/planned")
    with session_scope(url) as s:
        eval_crud.add_scenes(session=s, evaluation_id=planned, scenes=_rows(2))
    unplanned = _evaluation(url, "/unplanned")
    _age(url, Evaluation, unplanned, sent_at=LONG_AGO, created_at=LONG_AGO)
    being_planned = _evaluation(url, "/being-planned")
    _age(url, Evaluation, being_planned, sent_at=LONG_AGO)
    assert _claim_plan(url, being_planned) is not None
    with session_scope(url) as s:
        lost = orphaned_work(session=s, sent_before=utcnow() - LOST_AFTER)
        pks = list(s.scalars(select(EvaluationScene.id).order_by(EvaluationScene.id)))
    assert lost.jobs == [("lost", "localize")]
    assert lost.scenes == pks  # never stamped as sent (rows of a planner without fan-out)
    assert lost.plans == [unplanned]
    with session_scope(url) as s:  # re-stamped: another reaper finds nothing
        assert len(orphaned_work(session=s, sent_before=utcnow() - LOST_AFTER)) == 0


def test_a_scene_that_fails_is_retried_once_then_failed_with_its_reason(
    settings: Settings,
) -> None:
    url = settings.resolved_database_url
    ev_id = _evaluation(url)
    with session_scope(url) as s:
        eval_crud.add_scenes(session=s, evaluation_id=ev_id, scenes=_rows(1))
        pk = int(s.scalar(select(EvaluationScene.id)))
    outcomes = []
    for _ in range(2):
        with session_scope(url) as s:
            claim = eval_crud.claim_scene(session=s, scene_pk=pk, stale_after=STALE_AFTER)
        assert claim is not None
        with session_scope(url) as s:
            outcomes.append(eval_crud.fail_scene(session=s, claim=claim,
                                                 error="PermissionError: read-only"))
            sc = s.get(EvaluationScene, pk)
            assert sc is not None and sc.error == "PermissionError: read-only"
            eval_crud.maybe_finish_evaluation(session=s, evaluation_id=ev_id)
    assert outcomes == [True, False]
    with session_scope(url) as s:
        sc = s.get(EvaluationScene, pk)
        assert sc is not None and (sc.state, sc.attempts, sc.failures) == ("failed", 2, 2)
        assert eval_crud.get_evaluation(session=s, evaluation_id=ev_id).state == "finished"


def test_one_reaper_pass_resends_a_dead_planner_then_lost_work(settings: Settings) -> None:
    """reap_once through a real broker (the embedded one): stale claims first; lost messages
    only while the queue is empty, so a message waiting in it is never doubled."""
    url = settings.resolved_database_url
    app = make_celery(settings, queue="reap-test")
    queue = TaskQueue(app)
    queue.ping_broker()  # declares the queue, as a worker does
    ev_id = _evaluation(url)
    assert _claim_plan(url, ev_id) is not None
    _age(url, Evaluation, ev_id, heartbeat_at=STALE_AFTER + timedelta(seconds=1))
    with session_scope(url) as s:
        job_crud.create_job(session=s, job_id="lost", kind="localize", options={})
    _age(url, Job, "lost", created_at=LONG_AGO)
    first = reap_once(app, settings, "reap-test")
    assert first.stale.plans == [ev_id] and len(first.lost) == 0
    assert queue.queue_depth() == 1
    assert len(reap_once(app, settings, "reap-test").lost) == 0  # the queue holds a message
    with app.connection_for_write() as conn:
        conn.default_channel.queue_purge("reap-test")
    second = reap_once(app, settings, "reap-test")
    assert second.lost.jobs == [("lost", "localize")] and queue.queue_depth() == 1


@pytest.mark.services
def test_an_empty_redis_queue_has_depth_zero(tmp_path: Path, redis_url: str) -> None:
    """Redis keeps a queue as a list that does not exist while empty: a passive declare says
    NOT_FOUND. That is depth 0 (it was an error: the reaper never looked for lost messages on
    Redis, and /metrics reported the broker down)."""
    import uuid

    s = Settings(data_dir=tmp_path / "data", broker_url=redis_url)
    q = f"geoloc-test-{uuid.uuid4().hex[:8]}"
    app = make_celery(s, queue=q)
    queue = TaskQueue(app)
    queue.ping_broker()
    try:
        assert queue.queue_depth() == 0
        app.send_task("geoloc.localize", args=["nope"], queue=q)
        assert queue.queue_depth() == 1
    finally:
        import redis

        redis.Redis.from_url(redis_url).delete(q, f"_kombu.binding.{q}")
