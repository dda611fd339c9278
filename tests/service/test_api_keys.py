"""Client API keys: created by the CLI (hash only stored), required on /jobs when configured,
each client sees and deletes only its own jobs; evaluations are admin-only, under one folder."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner
from fastapi.testclient import TestClient
from sqlalchemy import text
from svc_helpers import good_zip

from service.config import Settings
from service.db import get_engine, upgrade_database

pytestmark = pytest.mark.services
ADMIN = {"Authorization": "Bearer s3cret"}


def _cli(settings: Settings, *args: str):  # type: ignore[no-untyped-def]
    from service.cli import cli

    env = {"GEOLOC_DATA_DIR": str(settings.data_dir), "GEOLOC_DATABASE_URL":
           settings.resolved_database_url}
    from service.config import get_settings

    get_settings.cache_clear()
    try:
        return CliRunner().invoke(cli, list(args), env=env)
    finally:
        get_settings.cache_clear()


def _app(settings: Settings, queue_name: str) -> TestClient:
    from service.api.deps import TaskQueue
    from service.api.main import create_app
    from service.jobs.celery_app import make_celery

    return TestClient(create_app(settings, TaskQueue(make_celery(settings, queue=queue_name))))


def _post(client: TestClient, headers: dict[str, str] | None = None):  # type: ignore[no-untyped-def]
    return client.post("/jobs", files={"file": ("scene.zip", good_zip(), "application/zip")},
                       headers=headers or {})


@pytest.fixture
def keyed(tmp_path: Path, db_url: str) -> Settings:
    s = Settings(data_dir=tmp_path / "data", database_url=db_url, admin_token="s3cret",
                 require_api_keys=True)
    upgrade_database(s.resolved_database_url)
    return s


def test_cli_creates_lists_and_revokes_and_stores_only_the_hash(keyed: Settings) -> None:
    made = _cli(keyed, "api-key", "create", "alice")
    assert made.exit_code == 0, made.output
    key = made.stdout.strip().splitlines()[0]
    assert key.startswith("gk_") and len(key) > 40
    with get_engine(keyed.resolved_database_url).connect() as conn:
        dump = json.dumps([list(map(str, r)) for r in conn.execute(
            text("SELECT * FROM api_clients"))])
    assert key not in dump and key[:10] in dump  # the hash and a prefix, never the key
    assert _cli(keyed, "api-key", "create", "alice").exit_code != 0  # names are unique
    listed = _cli(keyed, "api-key", "list")
    assert "alice" in listed.output and "active" in listed.output and key not in listed.output
    assert _cli(keyed, "api-key", "revoke", "alice").exit_code == 0
    assert "revoked" in _cli(keyed, "api-key", "list").output
    assert _cli(keyed, "api-key", "revoke", "alice").exit_code != 0


def test_clients_see_and_delete_only_their_own_jobs(keyed: Settings, queue_name: str) -> None:
    from service.crud.clients import create_client
    from service.db import session_scope

    with session_scope(keyed.resolved_database_url) as s:
        _, key_a = create_client(session=s, name="a")
        _, key_b = create_client(session=s, name="b")
    a, b = {"Authorization": f"Bearer {key_a}"}, {"Authorization": f"Bearer {key_b}"}
    with _app(keyed, queue_name) as c:
        assert _post(c).status_code == 401
        assert c.get("/jobs").status_code == 401
        assert _post(c, {"Authorization": "Bearer gk_forged"}).status_code == 401
        job_a = _post(c, a).json()["id"]
        job_b = _post(c, b).json()["id"]
        assert [j["id"] for j in c.get("/jobs", headers=a).json()["data"]] == [job_a]
        assert c.get("/jobs", headers=a).json()["total"] == 1
        assert c.get(f"/jobs/{job_b}", headers=a).status_code == 404
        assert c.get(f"/jobs/{job_b}/renders/0", headers=a).status_code == 404
        assert c.get(f"/jobs/{job_b}/state", headers=a).status_code == 404
        assert c.get(f"/jobs/{job_b}/state", headers=b).json()["state"] == "queued"
        assert c.delete(f"/jobs/{job_b}", headers=a).status_code == 404
        assert c.get(f"/jobs/{job_b}", headers=b).json()["state"] == "queued"
        assert c.get("/jobs", headers=ADMIN).json()["total"] == 2  # the admin sees all
        assert c.delete(f"/jobs/{job_a}", headers=a).status_code == 204
        assert c.get(f"/jobs/{job_a}", headers=ADMIN).json()["state"] == "cancelled"
        with session_scope(keyed.resolved_database_url) as s:
            from service.crud.clients import revoke_client

            assert revoke_client(session=s, name="b")
        r = c.get(f"/jobs/{job_b}", headers=b)
        assert r.status_code == 401 and "revoked" in r.json()["detail"]


def test_keys_default_on_in_production_and_open_in_development(tmp_path: Path) -> None:
    assert Settings(environment="production", admin_token="x" * 20).api_keys_required
    assert not Settings(environment="production", admin_token="x" * 20,
                        require_api_keys=False).api_keys_required
    assert not Settings().api_keys_required
    from service.api.main import access_mode

    assert access_mode(Settings()).startswith("OPEN")


def test_open_mode_says_so_on_start(tmp_path: Path, queue_name: str,
                                    caplog: pytest.LogCaptureFixture) -> None:
    s = Settings(data_dir=tmp_path / "data")
    upgrade_database(s.resolved_database_url)
    with caplog.at_level("INFO", logger="uvicorn.error"), _app(s, queue_name) as c:
        assert _post(c).status_code == 202  # no key needed
    assert any("OPEN: API keys are not required" in r.message for r in caplog.records)


def test_openapi_shows_the_bearer_scheme(keyed: Settings, queue_name: str) -> None:
    with _app(keyed, queue_name) as c:
        spec = c.get("/openapi.json").json()
    assert spec["components"]["securitySchemes"]["bearer"] == {
        "type": "http", "scheme": "bearer",
        "description": "An API key from `geoloc api-key create`, or GEOLOC_ADMIN_TOKEN."}
    for path, method in (("/jobs", "post"), ("/jobs", "get"), ("/jobs/{job_id}", "delete"),
                         ("/evaluations", "post"), ("/admin/gallery/reindex", "post")):
        assert {"bearer": []} in spec["paths"][path][method]["security"], (path, method)
    assert "multipart/form-data" in spec["paths"]["/jobs"]["post"]["requestBody"]["content"]


def test_evaluations_are_admin_only_and_confined_to_the_datasets_dir(
        tmp_path: Path, db_url: str, queue_name: str) -> None:
    (tmp_path / "datasets" / "u1652").mkdir(parents=True)
    (tmp_path / "datasets" / "link").symlink_to("/etc")
    s = Settings(data_dir=tmp_path / "data", database_url=db_url, admin_token="s3cret",
                 datasets_dir=tmp_path / "datasets")
    upgrade_database(s.resolved_database_url)
    body = {"layout": "university1652"}
    with _app(s, queue_name) as c:
        assert c.post("/evaluations", json={**body, "dataset_path": "u1652"}).status_code == 401
        r = c.post("/evaluations", json={**body, "dataset_path": "u1652"},
                   headers={"Authorization": "Bearer nope"})
        assert r.status_code == 403
        for bad in ("/", "/etc", "../../", "u1652/../..", "link", str(tmp_path / "data"),
                    "a\x00b", ""):
            r = c.post("/evaluations", json={**body, "dataset_path": bad}, headers=ADMIN)
            assert r.status_code == 422, (bad, r.text)
            assert "inside the datasets folder" in r.json()["detail"] or "NUL" in r.text
        # Existing and missing folders inside get the same answer: the worker reports later.
        for ok in ("u1652", "missing", str(tmp_path / "datasets" / "u1652")):
            r = c.post("/evaluations", json={**body, "dataset_path": ok}, headers=ADMIN)
            assert r.status_code in (200, 202), (ok, r.text)
        assert c.get("/evaluations/x").status_code == 401
    off = Settings(data_dir=tmp_path / "data2", admin_token="s3cret")
    upgrade_database(off.resolved_database_url)
    with _app(off, queue_name) as c:
        r = c.post("/evaluations", json={**body, "dataset_path": "u1652"}, headers=ADMIN)
        assert r.status_code == 403 and "GEOLOC_DATASETS_DIR" in r.json()["detail"]
