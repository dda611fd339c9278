from __future__ import annotations

from pathlib import Path

from sqlalchemy import inspect

from service.db import get_engine, upgrade_database
from service.models import Base


def test_upgrade_head_on_sqlite_matches_models(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'm.sqlite3'}"
    upgrade_database(url)
    upgrade_database(url)  # idempotent
    tables = set(inspect(get_engine(url)).get_table_names())
    assert "alembic_version" in tables
    assert set(Base.metadata.tables) <= tables


def test_upgrade_head_on_postgresql(pg_url: str) -> None:
    upgrade_database(pg_url)
    tables = set(inspect(get_engine(pg_url)).get_table_names())
    assert "alembic_version" in tables
    assert set(Base.metadata.tables) <= tables
