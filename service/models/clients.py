"""API clients: one row per key handed out by ``geoloc api-key create``. Only the key's SHA-256
is stored (keys are 256-bit random tokens, so a fast hash is enough); the key itself is printed
once and never kept."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import DateTime, Integer, String
from sqlalchemy.orm import Mapped, mapped_column

from service.models.base import Base, TimestampMixin


class ApiClient(TimestampMixin, Base):
    __tablename__ = "api_clients"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    key_prefix: Mapped[str] = mapped_column(String(12))  # first characters, to recognise a key
    key_hash: Mapped[str] = mapped_column(String(64), unique=True)  # sha256 hex of the key
    revoked_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
