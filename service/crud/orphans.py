"""Work whose message the broker lost: queued jobs, pending scenes of running evaluations and
unclaimed planning evaluations, sent long ago and never claimed. A Redis restarted without
persistence (or a worker killed after it took a message but before it claimed the work) loses
them, and nothing else would ever send them again.

The reaper asks for them only while the broker's queue is empty: then a message sent before
``sent_before`` and still unclaimed cannot be waiting in it. Each is re-stamped by a
conditional UPDATE, so of several workers' reapers one re-sends it, once per period."""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

from sqlalchemy import func, or_, select, update
from sqlalchemy.orm import Session

from service.models.base import utcnow
from service.models.evaluations import (
    PLANNING,
    RUNNING,
    SCENE_PENDING,
    Evaluation,
    EvaluationScene,
)
from service.models.jobs import QUEUED, Job

BATCH = 1000  # per kind and pass: the next pass waits for the queue to drain again


@dataclass
class Orphans:
    jobs: list[tuple[str, str]] = field(default_factory=list)  # (id, kind)
    scenes: list[int] = field(default_factory=list)
    plans: list[str] = field(default_factory=list)  # evaluation ids

    def __len__(self) -> int:
        return len(self.jobs) + len(self.scenes) + len(self.plans)


def _restamp(session: Session, model: Any, key: Any, where: tuple[Any, ...]) -> bool:
    res = session.execute(update(model).where(model.id == key, *where)
                          .values(sent_at=utcnow()))
    return res.rowcount == 1


def orphaned_work(*, session: Session, sent_before: datetime) -> Orphans:
    """The lost work, each re-stamped as sent now (returned to be re-sent)."""
    out = Orphans()
    job_where = (Job.state == QUEUED, Job.claim_token.is_(None),
                 func.coalesce(Job.sent_at, Job.created_at) < sent_before)
    for job_id, kind in session.execute(select(Job.id, Job.kind).where(*job_where)
                                        .order_by(Job.created_at).limit(BATCH)):
        if _restamp(session, Job, job_id, job_where):
            out.jobs.append((job_id, kind))
    running = select(Evaluation.id).where(Evaluation.state == RUNNING)
    # NULL: planned before sends were stamped, or never sent.
    scene_where = (EvaluationScene.state == SCENE_PENDING,
                   EvaluationScene.evaluation_id.in_(running),
                   or_(EvaluationScene.sent_at.is_(None), EvaluationScene.sent_at < sent_before))
    for (pk,) in session.execute(select(EvaluationScene.id).where(*scene_where)
                                 .order_by(EvaluationScene.id).limit(BATCH)):
        if _restamp(session, EvaluationScene, pk, scene_where):
            out.scenes.append(int(pk))
    plan_where = (Evaluation.state == PLANNING, Evaluation.claim_token.is_(None),
                  func.coalesce(Evaluation.sent_at, Evaluation.created_at) < sent_before)
    for (ev_id,) in session.execute(select(Evaluation.id).where(*plan_where).limit(BATCH)):
        if _restamp(session, Evaluation, ev_id, plan_where):
            out.plans.append(str(ev_id))
    return out
