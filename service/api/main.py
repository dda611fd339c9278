"""The FastAPI application: routers gathered here, one per resource."""

from __future__ import annotations

from fastapi import APIRouter, FastAPI

from service.api.deps import TaskQueue
from service.api.routes import admin, artefacts, evaluations, gallery, health, jobs, ui
from service.config import Settings, get_settings

api_router = APIRouter()
for _module in (jobs, artefacts, gallery, evaluations, admin, health, ui):
    api_router.include_router(_module.router)

# Multipart framing and the options field ride on top of the zip itself.
FORM_OVERHEAD_BYTES = 1 << 20


def create_app(settings: Settings | None = None, queue: TaskQueue | None = None) -> FastAPI:
    """Build the app. ``geoloc serve`` runs the migrations before serving it."""
    from worker.celery_app import make_celery

    settings = settings or get_settings()
    app = FastAPI(
        title="geoloc",
        summary="Training-free geo-localization of drone imagery by iterative rendering.",
        version="0.1.0",
        # Starlette streams the body and answers 413 as soon as it passes the cap (and at once
        # for a too large Content-Length), before the upload reaches our code.
        max_body_size=settings.upload_max_bytes + FORM_OVERHEAD_BYTES,
    )
    app.state.settings = settings
    app.state.queue = queue or TaskQueue(make_celery(settings))
    app.include_router(api_router)
    return app
