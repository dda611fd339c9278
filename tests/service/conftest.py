"""Fixtures of the job-service tests: real databases, real brokers, real worker processes."""

from __future__ import annotations

import contextlib
import os
import random
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.api.deps import TaskQueue
from service.api.main import create_app
from service.commands._process import stop_group
from service.config import Settings
from service.db import upgrade_database

# Under --import-mode=importlib test modules cannot import each other; the helpers module is
# made importable by putting this folder on sys.path.
sys.path.insert(0, str(Path(__file__).resolve().parent))

REDIS_URL = "redis://127.0.0.1:6379"


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'data' / 'geoloc.sqlite3'}"
    return request.getfixturevalue("fresh_pg_url")


@pytest.fixture
def queue_name() -> str:
    return f"geoloc-test-{uuid.uuid4().hex[:8]}"


def _settings(tmp_path: Path, **kw: object) -> Settings:
    s = Settings(data_dir=tmp_path / "data", admin_token="s3cret", **kw)  # type: ignore[arg-type]
    upgrade_database(s.resolved_database_url)
    return s


@pytest.fixture
def settings(tmp_path: Path, db_url: str) -> Settings:
    """SQLite or PostgreSQL, with the embedded SQLite broker under the test's data dir."""
    return _settings(tmp_path, database_url=db_url)


@pytest.fixture
def client(settings: Settings, queue_name: str) -> Iterator[TestClient]:
    from service.jobs.celery_app import make_celery

    app = create_app(settings, TaskQueue(make_celery(settings, queue=queue_name)))
    with TestClient(app) as c:
        yield c


@pytest.fixture
def redis_url() -> str:
    """A random Redis DB (1-15; 0 is left for people); queue names are unique per test too."""
    import redis

    db = random.randint(1, 15)
    r = redis.Redis.from_url(f"{REDIS_URL}/{db}")
    r.ping()
    return f"{REDIS_URL}/{db}"


class WorkerProcess:
    """A real `geoloc worker` in its own process group; always terminated."""

    def __init__(self, env: dict[str, str], queue: str, log: Path) -> None:
        self.log_path = log
        self._log = open(log, "ab")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "worker", "--queues", queue],
            env=env, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True,
        )

    def wait_ready(self, timeout: float = 60) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if b" ready." in self.log_path.read_bytes():
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.2)
        raise AssertionError(f"worker did not start:\n{self.log_path.read_text()[-3000:]}")

    def kill(self, sig: int = signal.SIGKILL) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, sig)

    def stop(self) -> None:
        stop_group(self.proc)
        self.kill(signal.SIGKILL)  # pool children left behind
        self._log.close()


@pytest.fixture
def start_worker(tmp_path: Path) -> Iterator[Callable[..., WorkerProcess]]:
    started: list[WorkerProcess] = []

    def start(settings: Settings, queue: str, wait: bool = True) -> WorkerProcess:
        env = {k: v for k, v in os.environ.items() if not k.startswith("GEOLOC_")}
        env["GEOLOC_DATA_DIR"] = str(settings.data_dir)
        env["GEOLOC_ADMIN_TOKEN"] = "s3cret"
        if settings.database_url:
            env["GEOLOC_DATABASE_URL"] = settings.database_url
        if settings.broker_url:
            env["GEOLOC_BROKER_URL"] = settings.broker_url
        w = WorkerProcess(env, queue, tmp_path / f"worker{len(started)}.log")
        started.append(w)
        if wait:
            w.wait_ready()
        return w

    yield start
    for w in started:
        w.stop()
