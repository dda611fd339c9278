"""The planning of an evaluation, claimed like a job: the planner (the worker listing the
dataset and creating the scene rows) takes a token, beats while it lists, and writes the rows
and the fan-out only under that token. A planner that died stops beating; the reaper releases
its claim and re-sends the plan (bounded attempts), and the re-plan adds no row twice."""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from service.crud.evaluations import (
    SceneRow,
    insert_missing_scenes,
    maybe_finish_evaluation,
    unfinished_scene_ids,
)
from service.crud.jobs import ClaimLost, naive_utc
from service.models.base import utcnow
from service.models.evaluations import FAILED, PLANNING, RUNNING, Evaluation, EvaluationScene


@dataclass(frozen=True)
class PlanClaim:
    evaluation_id: str
    token: str
    attempt: int
    dataset_path: str
    layout: str
    options: dict[str, Any]


def _died_reason(attempts: int) -> str:
    return (f"its planner stopped {attempts} times (killed or out of memory) in {attempts} "
            "attempts; not retried")


def claim_planning(*, session: Session, evaluation_id: str, stale_after: timedelta,
                   max_attempts: int) -> PlanClaim | None:
    """Take the planning for one attempt, or None when it must not run now: the evaluation
    is gone or past planning, or a live planner has it (a duplicate delivery). A claim whose
    planner stopped beating is taken over; past ``max_attempts`` the evaluation is failed."""
    ev = session.get(Evaluation, evaluation_id)
    if ev is None or ev.state != PLANNING:
        return None
    now = utcnow()
    if ev.claim_token is not None and ev.heartbeat_at is not None and (
            naive_utc(ev.heartbeat_at) > naive_utc(now - stale_after)):
        return None
    if ev.attempts >= max_attempts:
        session.execute(update(Evaluation).where(Evaluation.id == evaluation_id).values(
            state=FAILED, claim_token=None, finished_at=now, error=_died_reason(ev.attempts)))
        return None
    # Read before the UPDATE: it also refreshes ``ev`` (the session synchronises it).
    token, attempt = uuid.uuid4().hex, ev.attempts + 1
    claim = PlanClaim(evaluation_id, token, attempt, ev.dataset_path, ev.layout,
                      dict(ev.options or {}))
    cond = (Evaluation.claim_token.is_(None) if ev.claim_token is None
            else Evaluation.claim_token == ev.claim_token)
    res = session.execute(update(Evaluation).where(
        Evaluation.id == evaluation_id, Evaluation.state == PLANNING, cond,
        Evaluation.attempts == ev.attempts,
    ).values(claim_token=token, heartbeat_at=now, attempts=Evaluation.attempts + 1))
    return claim if res.rowcount == 1 else None


def _owned(claim: PlanClaim) -> Any:
    return (Evaluation.id == claim.evaluation_id, Evaluation.claim_token == claim.token,
            Evaluation.state == PLANNING)


def planning_heartbeat(*, session: Session, claim: PlanClaim) -> None:
    """Keep the claim alive; ClaimLost once another planner took it over (or it was failed).
    On PostgreSQL the UPDATE also locks the row until commit: writes under it are fenced."""
    res = session.execute(update(Evaluation).where(*_owned(claim))
                          .values(heartbeat_at=utcnow()))
    if res.rowcount != 1:
        raise ClaimLost(None)


def store_plan(*, session: Session, claim: PlanClaim, scenes: list[SceneRow]) -> list[int]:
    """The scene rows not stored yet, under the claim; returns the ids still to run."""
    planning_heartbeat(session=session, claim=claim)  # fence first: a stale planner adds none
    insert_missing_scenes(session=session, evaluation_id=claim.evaluation_id, scenes=scenes)
    return unfinished_scene_ids(session=session, evaluation_id=claim.evaluation_id)


def finish_planning(*, session: Session, claim: PlanClaim, sent: list[int]) -> None:
    """After the fan-out was sent: the evaluation runs, the sent scenes carry their send time,
    and it is finished at once if every scene was done before. A planner that dies before
    this is re-run; its scenes are then sent again (a duplicate delivery only skips)."""
    res = session.execute(update(Evaluation).where(*_owned(claim))
                          .values(state=RUNNING, claim_token=None))
    if res.rowcount != 1:
        raise ClaimLost(None)
    if sent:
        session.execute(update(EvaluationScene).where(EvaluationScene.id.in_(sent))
                        .values(sent_at=utcnow()))
    maybe_finish_evaluation(session=session, evaluation_id=claim.evaluation_id)


def fail_planning(*, session: Session, claim: PlanClaim, error: str) -> None:
    session.execute(update(Evaluation).where(*_owned(claim)).values(
        state=FAILED, claim_token=None, error=error, finished_at=utcnow()))


def release_stale_planning(*, session: Session, stale_after: timedelta,
                           max_attempts: int) -> list[str]:
    """Planning evaluations whose planner stopped beating: released (still planning, no
    claim) and returned to be re-sent; after ``max_attempts`` planners died, failed with that
    reason instead. The conditional UPDATE makes one of several reapers act on each."""
    cutoff = utcnow() - stale_after
    stale = session.execute(select(Evaluation.id, Evaluation.claim_token, Evaluation.attempts)
                            .where(Evaluation.state == PLANNING,
                                   Evaluation.claim_token.is_not(None),
                                   Evaluation.heartbeat_at < cutoff)).all()
    resend = []
    for evaluation_id, token, attempts in stale:
        give_up = attempts >= max_attempts
        values: dict[str, Any] = (
            {"state": FAILED, "finished_at": utcnow(), "error": _died_reason(attempts)}
            if give_up else {"sent_at": utcnow()})
        res = session.execute(update(Evaluation).where(
            Evaluation.id == evaluation_id, Evaluation.claim_token == token,
            Evaluation.state == PLANNING, Evaluation.heartbeat_at < cutoff,
        ).values(claim_token=None, **values))
        if res.rowcount == 1 and not give_up:
            resend.append(str(evaluation_id))
    return resend
