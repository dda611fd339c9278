"""Request dependencies as ``Annotated`` aliases: settings, DB session, task queue, admin auth."""

from __future__ import annotations

import hmac
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Annotated, Any
from urllib.parse import urlsplit

from celery import Celery
from fastapi import Depends, HTTPException, Request, Security
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from service.config import Settings
from service.crud.clients import client_for_key
from service.db import session_scope
from service.jobs.celery_app import queue_depth

log = logging.getLogger(__name__)


# Dependencies that do no I/O are ``async def``: FastAPI runs a plain ``def`` one in the thread
# pool, a hop that cost more than the status read itself (bench/service.py).
async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


SettingsDep = Annotated[Settings, Depends(get_settings)]


def get_session(settings: SettingsDep) -> Iterator[Session]:
    with session_scope(settings.resolved_database_url) as session:
        yield session


SessionDep = Annotated[Session, Depends(get_session)]


class TaskQueue:
    """Sends tasks by name: the API never imports the runner or stage code."""

    def __init__(self, app: Celery) -> None:
        self.app = app

    def send(self, name: str, *args: Any) -> str:
        return self.app.send_task(name, args=list(args)).id

    def revoke(self, task_id: str) -> None:
        # Best effort: SQL state is what a worker obeys (it checks it between stages), and some
        # brokers (kombu's SQL transport) carry no broadcast to deliver a revoke.
        try:
            self.app.control.revoke(task_id)
        except Exception:
            log.warning("revoke of %s not delivered", task_id, exc_info=True)

    def ping_broker(self) -> None:
        # Declaring the queue (as the worker does) makes every transport really talk to its
        # server or file; ensure_connection alone is a no-op for the virtual transports.
        with self.app.connection_for_write() as conn:
            conn.ensure_connection(max_retries=1, timeout=3)
            conn.default_channel.queue_declare(
                queue=self.app.conf.task_default_queue, durable=True, auto_delete=False)


    def queue_depth(self) -> int:
        """Messages waiting in the default queue."""
        return queue_depth(self.app, self.app.conf.task_default_queue)


async def get_queue(request: Request) -> TaskQueue:
    return request.app.state.queue


QueueDep = Annotated[TaskQueue, Depends(get_queue)]


# One bearer scheme for both kinds of token, so OpenAPI shows it (and /docs can send it).
bearer = HTTPBearer(
    auto_error=False, scheme_name="bearer",
    description="An API key from `geoloc api-key create`, or GEOLOC_ADMIN_TOKEN.",
)
BearerDep = Annotated[HTTPAuthorizationCredentials | None, Security(bearer)]


def _is_admin_token(settings: Settings, token: str) -> bool:
    return bool(settings.admin_token) and hmac.compare_digest(
        token.encode(), (settings.admin_token or "").encode())


async def require_admin(settings: SettingsDep, credentials: BearerDep) -> None:
    if not settings.admin_token:
        raise HTTPException(403, "admin routes are disabled: GEOLOC_ADMIN_TOKEN is not set")
    if credentials is None or not credentials.credentials:
        raise HTTPException(401, "admin route: send 'Authorization: Bearer <token>'",
                            headers={"WWW-Authenticate": "Bearer"})
    if not _is_admin_token(settings, credentials.credentials):
        raise HTTPException(403, "admin route: wrong token")


AdminDep = Depends(require_admin)


@dataclass(frozen=True)
class Caller:
    """Who sends a /jobs request: an API client (sees its own jobs), the admin (sees all), or
    nobody in the open development mode (sees all, as there is no identity to filter by)."""

    client_id: int | None = None
    admin: bool = False

    @property
    def sees_all(self) -> bool:
        return self.client_id is None

    def owns(self, job_client_id: int | None) -> bool:
        return self.sees_all or job_client_id == self.client_id


def _client_id_for_key(url: str, key: str) -> int | None:
    with session_scope(url) as session:
        client = client_for_key(session=session, key=key)
        return None if client is None else client.id


# The web pages' sign-in (/ui/login) keeps the key in this cookie: HttpOnly (no script reads
# it) and SameSite=Strict (no other site's page makes the browser send it).
UI_COOKIE = "geoloc_key"
_SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


def lookup_caller(settings: Settings, token: str) -> Caller | None:
    """The caller a token names (the admin token or an active API key); None when it names
    nobody."""
    if _is_admin_token(settings, token):
        return Caller(admin=True)
    client_id = _client_id_for_key(settings.resolved_database_url, token)
    return None if client_id is None else Caller(client_id=client_id)


async def caller_for_token(settings: Settings, token: str) -> Caller | None:
    """``lookup_caller`` off the event loop; no thread-pool hop for the admin token."""
    if _is_admin_token(settings, token):
        return Caller(admin=True)
    return await run_in_threadpool(lookup_caller, settings, token)


def same_site_write(request: Request) -> bool:
    """False when the browser says a write comes from another origin: its Sec-Fetch-Site, or
    where an older browser sends none, its Origin against this request's host (neither: not a
    browser's cross-site request; SameSite=Strict also keeps the cookie off those)."""
    fetch_site = request.headers.get("sec-fetch-site")
    if fetch_site is not None:
        return fetch_site in ("same-origin", "none")
    origin = request.headers.get("origin")
    if origin is None:
        return True
    host = urlsplit(origin).netloc.lower()
    return host == request.headers.get("host", "").lower() or host == urlsplit(
        request.app.state.settings.public_base_url or "").netloc.lower()


def request_token(request: Request, credentials: HTTPAuthorizationCredentials | None) -> str:
    """The bearer token, else the web pages' cookie. A cookie rides on a write only from a
    page of this site: a browser that says the request comes from elsewhere is refused
    (Sec-Fetch-Site; SameSite=Strict already keeps the cookie off such requests)."""
    if credentials is not None and credentials.credentials:
        return credentials.credentials
    token = request.cookies.get(UI_COOKIE, "")
    if token and request.method not in _SAFE_METHODS and not same_site_write(request):
        raise HTTPException(403, "a signed-in write must come from this site's own pages")
    return token


async def get_caller(request: Request, settings: SettingsDep, credentials: BearerDep) -> Caller:
    # No session of its own unless a key must be looked up: the open mode and the admin token
    # cost no database round trip (and no thread-pool hop) per request.
    token = request_token(request, credentials)
    if token:
        caller = await caller_for_token(settings, token)
        if caller is None:
            raise HTTPException(401, "unknown or revoked API key",
                                headers={"WWW-Authenticate": "Bearer"})
        return caller
    if settings.api_keys_required:
        raise HTTPException(401, "send 'Authorization: Bearer <API key>' (see `geoloc api-key "
                                 "create`)", headers={"WWW-Authenticate": "Bearer"})
    return Caller()


CallerDep = Annotated[Caller, Depends(get_caller)]


def base_url(request: Request, settings: Settings) -> str:
    """Where response URLs start: GEOLOC_PUBLIC_BASE_URL; else the request's base when its Host
    is an allowed one; else the API root path alone (relative URLs), so that a forged Host
    header never ends up in a link."""
    if settings.public_base_url:
        return settings.public_base_url.rstrip("/")
    host = (request.url.hostname or "").lower().strip("[]")
    if host and host in {h.lower().strip("[]") for h in settings.allowed_hosts}:
        return str(request.base_url).rstrip("/")
    return str(request.scope.get("root_path", "")).rstrip("/")
