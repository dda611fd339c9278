"""/healthz: can this API reach its database and its broker?"""

from __future__ import annotations

from fastapi import APIRouter, Response
from sqlalchemy import text

from service.api import schemas
from service.api.deps import QueueDep, SessionDep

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
