"""Evaluation rows: created (or found again) by the API, filled scene by scene by workers."""

from __future__ import annotations

import hashlib
import json
import uuid
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session, selectinload

from service.crud.jobs import ClaimLost, naive_utc
from service.models.base import utcnow
from service.models.evaluations import (
    FINISHED,
    PLANNING,
    RUNNING,
    SCENE_FAILED,
    SCENE_PENDING,
    SCENE_RUNNING,
    SCENE_SUCCEEDED,
    Evaluation,
    EvaluationScene,
)

MAX_SCENE_FAILURES = 2  # attempts ending in an error before a scene is failed: one retry


def evaluation_key(dataset_path: str, layout: str, options: dict[str, Any]) -> str:
    canon = json.dumps([dataset_path, layout, options], sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canon.encode()).hexdigest()


def get_or_create_evaluation(
    *, session: Session, dataset_path: str, layout: str, options: dict[str, Any]
) -> tuple[Evaluation, bool]:
    """The evaluation of this (dataset, layout, options), created if new; re-posting resumes."""
    key = evaluation_key(dataset_path, layout, options)
    ev = session.scalars(select(Evaluation).where(Evaluation.key == key)).one_or_none()
    if ev is not None:
        # A new request: its planner gets a fresh budget of attempts (a live planner keeps
        # its claim; the re-sent plan message then skips).
        ev.state, ev.error, ev.finished_at = PLANNING, None, None
        ev.attempts, ev.sent_at = 0, utcnow()
        return ev, False
    ev = Evaluation(id=uuid.uuid4().hex, key=key, dataset_path=dataset_path, layout=layout,
                    options=options, state=PLANNING, attempts=0, sent_at=utcnow())
    session.add(ev)
    session.flush()
    return ev, True


def get_evaluation(*, session: Session, evaluation_id: str,
                   with_scenes: bool = False) -> Evaluation | None:
    stmt = select(Evaluation).where(Evaluation.id == evaluation_id)
    if with_scenes:
        stmt = stmt.options(selectinload(Evaluation.scenes))
    return session.scalars(stmt).one_or_none()




@dataclass(frozen=True)
class SceneRow:
    scene_id: str
    images_dir: str
    true_tile_id: str
    truth: dict[str, Any]


def insert_missing_scenes(*, session: Session, evaluation_id: str,
                          scenes: list[SceneRow]) -> None:
    """Rows for the scenes not stored yet: planning twice adds nothing (and the unique
    (evaluation_id, scene_id) constraint refuses a duplicate that slipped past the check)."""
    existing = set(session.scalars(select(EvaluationScene.scene_id)
                                   .where(EvaluationScene.evaluation_id == evaluation_id)))
    session.add_all(
        EvaluationScene(evaluation_id=evaluation_id, scene_id=r.scene_id, images_dir=r.images_dir,
                        true_tile_id=r.true_tile_id, truth=r.truth, state=SCENE_PENDING,
                        attempts=0, failures=0)
        for r in scenes if r.scene_id not in existing
    )
    session.flush()


def add_scenes(*, session: Session, evaluation_id: str, scenes: list[SceneRow]) -> None:
    """A planned evaluation without a planner (fixtures, tools): rows in, state running."""
    insert_missing_scenes(session=session, evaluation_id=evaluation_id, scenes=scenes)
    session.execute(update(Evaluation).where(Evaluation.id == evaluation_id)
                    .values(state=RUNNING))


def unfinished_scene_ids(*, session: Session, evaluation_id: str) -> list[int]:
    return list(session.scalars(
        select(EvaluationScene.id).where(EvaluationScene.evaluation_id == evaluation_id,
                                         EvaluationScene.state != SCENE_SUCCEEDED)
        .order_by(EvaluationScene.id)))


@dataclass(frozen=True)
class SceneClaim:
    scene_pk: int
    token: str
    evaluation_id: str
    scene_id: str
    images_dir: str
    true_tile_id: str
    truth: dict[str, Any]
    options: dict[str, Any]


def claim_scene(*, session: Session, scene_pk: int, stale_after: timedelta) -> SceneClaim | None:
    sc = session.get(EvaluationScene, scene_pk)
    if sc is None or sc.state == SCENE_SUCCEEDED:
        return None
    now = utcnow()
    if sc.state == SCENE_RUNNING and sc.heartbeat_at is not None and (
        naive_utc(sc.heartbeat_at) > naive_utc(now - stale_after)
    ):
        return None  # a live worker has it
    token = uuid.uuid4().hex
    res = session.execute(
        update(EvaluationScene).where(EvaluationScene.id == scene_pk,
                                      EvaluationScene.state == sc.state,
                                      EvaluationScene.attempts == sc.attempts)
        .values(state=SCENE_RUNNING, claim_token=token, heartbeat_at=now, started_at=now,
                finished_at=None,  # a re-run's time is measured from this claim alone
                attempts=EvaluationScene.attempts + 1, error=None))
    if res.rowcount != 1:
        return None
    return SceneClaim(scene_pk, token, sc.evaluation_id, sc.scene_id, sc.images_dir,
                      sc.true_tile_id, dict(sc.truth or {}), dict(sc.evaluation.options or {}))


def _owned(claim: SceneClaim) -> Any:
    return (EvaluationScene.id == claim.scene_pk, EvaluationScene.claim_token == claim.token,
            EvaluationScene.state == SCENE_RUNNING)


def scene_heartbeat(*, session: Session, claim: SceneClaim) -> None:
    res = session.execute(update(EvaluationScene).where(*_owned(claim))
                          .values(heartbeat_at=utcnow()))
    if res.rowcount != 1:
        raise ClaimLost(None)


def finish_scene(*, session: Session, claim: SceneClaim, rank: int | None, ap: float,
                 error_m: float | None, ranking: list[str],
                 iteration_ranks: list[int | None] | None = None) -> None:
    """Store a scene's result; ``iteration_ranks`` is the true tile's rank after each
    iteration, T=0 first (None: not given, shown as unknown)."""
    res = session.execute(update(EvaluationScene).where(*_owned(claim)).values(
        state=SCENE_SUCCEEDED, rank=rank, ap=ap, error_m=error_m, ranking=ranking,
        iteration_ranks=iteration_ranks, finished_at=utcnow()))
    if res.rowcount != 1:
        raise ClaimLost(None)


def fail_scene(*, session: Session, claim: SceneClaim, error: str,
               max_failures: int = MAX_SCENE_FAILURES) -> bool:
    """Store the reason a scene's attempt failed. Below ``max_failures`` failed attempts the
    scene goes back to pending (True: re-send it): a fault of the moment (a database restart,
    a full disk) costs one re-run, not the scene; a scene that fails every time is failed."""
    now = utcnow()
    res = session.execute(update(EvaluationScene).where(
        *_owned(claim), EvaluationScene.failures < max_failures - 1,
    ).values(state=SCENE_PENDING, claim_token=None, error=error, sent_at=now,
             failures=EvaluationScene.failures + 1))
    if res.rowcount == 1:
        return True
    session.execute(update(EvaluationScene).where(*_owned(claim)).values(
        state=SCENE_FAILED, error=error, finished_at=now,
        failures=EvaluationScene.failures + 1))
    return False


def release_stale_scenes(*, session: Session, stale_after: timedelta,
                         max_attempts: int) -> list[int]:
    """Scenes whose worker stopped beating: released to pending, their pks returned to be
    re-sent (the broker would redeliver only after its visibility timeout, hours later); a
    scene that has taken ``max_attempts`` workers down is failed with that reason instead.
    The conditional UPDATE makes only one of several workers' reapers act on each scene."""
    cutoff = utcnow() - stale_after
    stale = session.execute(select(
        EvaluationScene.id, EvaluationScene.claim_token, EvaluationScene.attempts,
        EvaluationScene.evaluation_id,
    ).where(EvaluationScene.state == SCENE_RUNNING, EvaluationScene.heartbeat_at < cutoff)).all()
    resend = []
    for pk, token, attempts, evaluation_id in stale:
        give_up = attempts >= max_attempts
        values: dict[str, Any] = (
            {"state": SCENE_FAILED, "finished_at": utcnow(),
             "error": f"its worker stopped {attempts} times (killed or out of memory) "
                      f"in {attempts} attempts; not retried"}
            if give_up else {"state": SCENE_PENDING, "sent_at": utcnow()}
        )
        res = session.execute(update(EvaluationScene).where(
            EvaluationScene.id == pk, EvaluationScene.claim_token == token,
            EvaluationScene.state == SCENE_RUNNING, EvaluationScene.heartbeat_at < cutoff,
        ).values(claim_token=None, **values))
        if res.rowcount != 1:
            continue
        if give_up:
            maybe_finish_evaluation(session=session, evaluation_id=evaluation_id)
        else:
            resend.append(int(pk))
    return resend


def maybe_finish_evaluation(*, session: Session, evaluation_id: str) -> None:
    """Mark the evaluation finished once no scene is pending or running (no chord needed)."""
    open_count = session.scalar(select(func.count()).select_from(EvaluationScene).where(
        EvaluationScene.evaluation_id == evaluation_id,
        EvaluationScene.state.in_((SCENE_PENDING, SCENE_RUNNING))))
    if open_count == 0:
        session.execute(update(Evaluation).where(Evaluation.id == evaluation_id,
                                                 Evaluation.state == RUNNING)
                        .values(state=FINISHED, finished_at=utcnow()))
