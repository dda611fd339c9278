"""Creating a job row and enqueueing it as one step: either both happen or neither is left."""

from __future__ import annotations

import shutil
from typing import Any

from fastapi import HTTPException
from sqlalchemy.orm import Session

from service.api.deps import TaskQueue
from service.config import Settings
from service.crud import jobs as crud
from service.models.jobs import TASK_FOR_KIND


def submit_job(
    *, session: Session, queue: TaskQueue, settings: Settings, job_id: str, kind: str,
    options: dict[str, Any], images: list[str] | None = None, ignored: list[str] | None = None,
) -> None:
    try:
        crud.create_job(session=session, job_id=job_id, kind=kind, options=options,
                        images=images, ignored=ignored)
        session.commit()  # the row must exist before a worker can receive the task
        task_id = queue.send(TASK_FOR_KIND[kind], job_id)
    except Exception as exc:
        session.rollback()
        discard_job(session=session, settings=settings, job_id=job_id)
        raise HTTPException(503, f"could not queue the job: {type(exc).__name__}: {exc}") from exc
    crud.set_task_id(session=session, job_id=job_id, task_id=task_id)
    session.commit()


def discard_job(*, session: Session, settings: Settings, job_id: str) -> None:
    crud.delete_job(session=session, job_id=job_id)
    session.commit()
    shutil.rmtree(settings.jobs_dir / job_id, ignore_errors=True)
