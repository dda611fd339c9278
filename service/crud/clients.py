"""API clients: keys are created here, printed once by the CLI, and only their hash is kept."""

from __future__ import annotations

import hashlib
import hmac
import secrets

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.models.base import utcnow
from service.models.clients import ApiClient

KEY_PREFIX = "gk_"


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def create_client(*, session: Session, name: str) -> tuple[ApiClient, str]:
    """A new client and its key (the only time the key exists outside the caller)."""
    if session.scalars(select(ApiClient).where(ApiClient.name == name)).first() is not None:
        raise ValueError(f"an API client named {name!r} exists already")
    key = KEY_PREFIX + secrets.token_urlsafe(32)
    client = ApiClient(name=name, key_prefix=key[:10], key_hash=hash_key(key))
    session.add(client)
    session.flush()
    return client, key


def list_clients(*, session: Session) -> list[ApiClient]:
    return list(session.scalars(select(ApiClient).order_by(ApiClient.id)))


def revoke_client(*, session: Session, name: str) -> bool:
    """Revoke the client's key; False when no active client has that name."""
    client = session.scalars(select(ApiClient).where(ApiClient.name == name,
                                                     ApiClient.revoked_at.is_(None))).first()
    if client is None:
        return False
    client.revoked_at = utcnow()
    return True


def client_for_key(*, session: Session, key: str) -> ApiClient | None:
    """The active client whose key this is, or None."""
    digest = hash_key(key)
    client = session.scalars(select(ApiClient).where(ApiClient.key_hash == digest)).first()
    if client is None or client.revoked_at is not None:
        return None
    return client if hmac.compare_digest(client.key_hash, digest) else None
