"""The FastAPI application: routers gathered here, one per resource."""

from __future__ import annotations

import json
import logging
import math
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import APIRouter, FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.deps import TaskQueue
from service.api.routes import admin, artefacts, evaluations, gallery, health, jobs, ui
from service.config import Settings, get_settings
from service.uploads import too_large

api_router = APIRouter()
for _module in (jobs, artefacts, gallery, evaluations, admin, health, ui):
    api_router.include_router(_module.router)

# Multipart framing and the options field ride on top of the zip itself.
FORM_OVERHEAD_BYTES = 1 << 20
# Every other body is a small JSON document.
JSON_BODY_MAX_BYTES = 1 << 20


class _BodyTooLarge(Exception):
    pass


class BodyLimit:
    """Caps every request body: multipart uploads (POST /jobs, and any other form route) at
    the upload cap plus form overhead, all other bodies at JSON_BODY_MAX_BYTES. A too large
    Content-Length is refused before a byte is read, a body that grows past the cap as soon as
    it does; the answer is the API's one 413 shape, ``{"detail": reason}``, as for the caps
    checked inside the routes."""

    def __init__(self, app: ASGIApp, upload_max_bytes: int) -> None:
        self.app = app
        self.upload_limit = upload_max_bytes + FORM_OVERHEAD_BYTES

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope["headers"])
        upload = headers.get(b"content-type", b"").lower().startswith(b"multipart/form-data")
        limit = self.upload_limit if upload else JSON_BODY_MAX_BYTES
        what = "upload" if upload else "request body"
        length = headers.get(b"content-length")
        if length is not None and length.isdigit() and int(length) > limit:
            await _send_413(send, too_large(limit, what).message)
            return
        seen = 0
        started = False

        async def limited_receive() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise _BodyTooLarge
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except _BodyTooLarge:
            if started:
                raise
            await _send_413(send, too_large(limit, what).message)


async def _send_413(send: Send, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": 413,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})


def json_safe(value: Any) -> Any:
    """``value`` as standard JSON can carry it: a 422 echoes the input it refused, and that may
    hold what JSON text cannot (a NaN from a body's ``NaN`` token, a lone surrogate from a
    ``"\\udc80"`` escape); FastAPI's own handler then failed to render and answered 500."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, str):
        return value.encode("utf-8", "backslashreplace").decode("utf-8")
    if isinstance(value, dict):
        return {json_safe(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    return JSONResponse({"detail": json_safe(jsonable_encoder(exc.errors()))}, status_code=422)


def access_mode(settings: Settings) -> str:
    """One line on who may use /jobs, logged when the API starts."""
    if settings.api_keys_required:
        return "API keys required: /jobs needs 'Authorization: Bearer <key>' (geoloc api-key)"
    return ("OPEN: API keys are not required (GEOLOC_REQUIRE_API_KEYS is off, the development "
            "default): anyone who reaches this port may submit, read and delete every job")


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings: Settings = app.state.settings
    log = logging.getLogger("uvicorn.error")
    (log.info if settings.api_keys_required else log.warning)(access_mode(settings))
    yield


def create_app(settings: Settings | None = None, queue: TaskQueue | None = None) -> FastAPI:
    """Build the app. ``geoloc serve`` runs the migrations before serving it."""
    from service.jobs.celery_app import make_celery

    settings = settings or get_settings()
    app = FastAPI(
        title="geoloc",
        summary="Training-free geo-localization of drone imagery by iterative rendering.",
        version="0.1.0",
        lifespan=_lifespan,
    )
    app.add_middleware(BodyLimit, upload_max_bytes=settings.upload_max_bytes)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.state.settings = settings
    app.state.queue = queue or TaskQueue(make_celery(settings))
    app.include_router(api_router)
    return app
