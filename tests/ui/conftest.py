"""Fixtures of the result-page tests: a real SQLite-backed API, stored jobs, real processes."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.api.deps import TaskQueue
from service.api.main import create_app
from service.config import Settings
from service.db import upgrade_database

# Under --import-mode=importlib test modules cannot import each other: put this folder on the
# path for the shared helpers (rfc7946.py).
sys.path.insert(0, str(Path(__file__).resolve().parent))


@pytest.fixture
def indexed_town(tmp_path: Path) -> tuple[Settings, Path]:
    """A one-scene synthetic town whose gallery is indexed into a fresh data folder: the
    settings of that folder and the drone scene's directory."""
    from service.jobs.gallery import index_gallery
    from worker.synth import SynthConfig, make_dataset

    town = tmp_path / "town"
    make_dataset(town, SynthConfig(scenes=1, views=20, size=256, distractors=5, seed=11))
    settings = Settings(data_dir=tmp_path / "data")
    upgrade_database(settings.resolved_database_url)
    index_gallery(town / "test", "university1652", settings=settings)
    return settings, next((town / "test" / "query_drone").iterdir())


@pytest.fixture
def ui_settings(tmp_path: Path) -> Settings:
    s = Settings(data_dir=tmp_path / "data")  # SQLite DB + the embedded SQLite broker
    upgrade_database(s.resolved_database_url)
    s.jobs_dir.mkdir(parents=True, exist_ok=True)
    return s


@pytest.fixture
def ui_client(ui_settings: Settings) -> Iterator[TestClient]:
    from service.jobs.celery_app import make_celery

    app = create_app(ui_settings, TaskQueue(make_celery(ui_settings, queue="geoloc-ui-test")))
    with TestClient(app) as c:
        yield c
