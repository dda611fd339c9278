"""API routes through TestClient, on SQLite and on PostgreSQL (no worker: jobs stay queued)."""

from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient
from svc_helpers import good_zip, image_bytes, make_zip

from service.config import Settings
from service.crud import jobs as crud
from service.db import session_scope
from service.models.jobs import JobResult

pytestmark = pytest.mark.services


def _post(client: TestClient, data: bytes, options: dict | str | None = None):
    form = {"options": options if isinstance(options, str) else json.dumps(options)} \
        if options is not None else {}
    return client.post("/jobs", files={"file": ("scene.zip", data, "application/zip")}, data=form)


def test_submit_then_read_list_and_paging(client: TestClient, settings: Settings) -> None:
    r = _post(client, good_zip(), {"views": 4, "iterations": 2,
                                   "prior": {"lat": 30.5, "lon": 114.3, "radius_m": 500}})
    assert r.status_code == 202, r.text
    body = r.json()
    assert body["state"] == "queued" and body["images"] == 4
    assert body["status_url"].endswith(f"/jobs/{body['id']}")
    job = client.get(f"/jobs/{body['id']}").json()
    assert job["state"] == "queued" and job["progress"] == 0.0 and job["result"] is None
    assert job["options"]["prior"]["radius_m"] == 500
    assert len(job["images"]) == 4
    assert (settings.jobs_dir / body["id"] / "images").is_dir()
    for _ in range(2):
        assert _post(client, good_zip()).status_code == 202
    page = client.get("/jobs", params={"limit": 2, "offset": 0}).json()
    assert page["total"] == 3 and len(page["data"]) == 2
    rest = client.get("/jobs", params={"limit": 2, "offset": 2}).json()
    assert len(rest["data"]) == 1
    assert {j["id"] for j in page["data"] + rest["data"]} >= {body["id"]}


def test_bad_options_leave_nothing(client: TestClient, settings: Settings) -> None:
    for opts in ('{"iterations": -1}', '{"typo": 1}', "not json"):
        r = _post(client, good_zip(), opts)
        assert r.status_code == 422 and "invalid options" in r.json()["detail"]
    assert client.get("/jobs").json()["total"] == 0
    assert not settings.jobs_dir.exists() or not any(settings.jobs_dir.iterdir())


@pytest.mark.parametrize("data, status, text", [
    (b"plain bytes", 415, "not a zip"),
    (make_zip({"../x.jpg": image_bytes(), "a.jpg": image_bytes(), "b.jpg": image_bytes(),
               "c.jpg": image_bytes()}), 422, "unsafe member path"),
    (make_zip({"a.jpg": image_bytes(), "b.txt": b"x"}), 422, "at least 3 usable images"),
])
def test_bad_uploads_leave_no_job_and_no_files(client: TestClient, settings: Settings,
                                               data: bytes, status: int, text: str) -> None:
    r = _post(client, data)
    assert r.status_code == status and text in r.json()["detail"], r.text
    assert client.get("/jobs").json()["total"] == 0
    assert not settings.jobs_dir.exists() or not any(settings.jobs_dir.iterdir())


def test_oversize_upload_is_413(tmp_path, db_url: str, queue_name: str) -> None:  # type: ignore[no-untyped-def]
    from service.api.deps import TaskQueue
    from service.api.main import create_app
    from service.db import upgrade_database
    from service.jobs.celery_app import make_celery

    s = Settings(data_dir=tmp_path / "data", database_url=db_url, upload_max_bytes=2000)
    upgrade_database(s.resolved_database_url)
    with TestClient(create_app(s, TaskQueue(make_celery(s, queue=queue_name)))) as c:
        r = _post(c, good_zip(8))
        assert r.status_code == 413, r.text
        assert c.get("/jobs").json()["total"] == 0


def test_missing_file_is_422(client: TestClient) -> None:
    assert client.post("/jobs", data={"options": "{}"}).status_code == 422


def test_cancel_queued_job_then_delete_it(client: TestClient, settings: Settings) -> None:
    job_id = _post(client, good_zip()).json()["id"]
    assert client.delete(f"/jobs/{job_id}").status_code == 204
    job = client.get(f"/jobs/{job_id}").json()
    assert job["state"] == "cancelled" and job["finished_at"]
    # A worker that receives it now does not run it.
    from service.jobs.runner import run_job

    assert run_job(job_id, settings) == "skipped"
    assert client.delete(f"/jobs/{job_id}").status_code == 204  # finished: removed
    assert client.get(f"/jobs/{job_id}").status_code == 404
    assert not (settings.jobs_dir / job_id).exists()
    assert client.delete(f"/jobs/{job_id}").status_code == 404


def test_result_and_render_routes_serve_what_sql_holds(client: TestClient,
                                                       settings: Settings) -> None:
    """A succeeded job as the runner stores it (claim, progress, finish): read back over HTTP."""
    from datetime import timedelta

    job_id = _post(client, good_zip()).json()["id"]
    url = settings.resolved_database_url
    with session_scope(url) as s:
        claim = crud.claim_job(session=s, job_id=job_id, worker="t", max_attempts=3,
                               stale_after=timedelta(seconds=20))
    assert claim is not None
    for stage, frac, detail in [("reconstructing", 0.1, {}), ("training", 0.4, {}),
                                ("retrieving", 0.8, {"iteration": 1})]:
        with session_scope(url) as s:
            crud.record_progress(session=s, claim=claim, stage=stage, fraction=frac,
                                 detail=detail)
        if stage == "retrieving":
            live = client.get(f"/jobs/{job_id}").json()
            assert live["state"] == "retrieving" and live["iteration"] == 1
            assert live["progress"] == 0.8
            # What the viewer polls: the summary fields of the full read, nothing more.
            state = client.get(f"/jobs/{job_id}/state").json()
            assert state == {k: live[k] for k in state}
            assert set(state) == {"id", "kind", "state", "progress", "iteration", "error",
                                  "created_at", "finished_at"}
    png = image_bytes(".png")
    payload = {"mode": "full", "ranking": [{"tile_id": "t7", "score": 0.9}],
               "location": {"lat": 1.0, "lon": 2.0, "uncertainty_m": 5.0},
               "iterations": [{"iteration": 0, "ranking": [{"tile_id": "t7", "score": 0.8}],
                               "inliers": {"t7": 40}, "camera": {}, "render_path": "r/0.png"}],
               "timings": {"sfm": 1.5}, "notes": []}
    with session_scope(url) as s:
        crud.finish_job(session=s, claim=claim, renders={0: png}, result=JobResult(
            mode="full", top_tile_id="t7", top_score=0.9, lat=1.0, lon=2.0, uncertainty_m=5.0,
            payload=payload, artefacts={"splat:scene": "splat/scene.ply"}))
    job = client.get(f"/jobs/{job_id}").json()
    assert job["state"] == "succeeded" and job["progress"] == 1.0
    assert [e["stage"] for e in job["events"]] == ["reconstructing", "training", "retrieving"]
    assert all(e["finished_at"] for e in job["events"])
    assert set(job["stage_timings"]) == {"reconstructing", "training", "retrieving"}
    res = job["result"]
    assert res["top_tile_id"] == "t7" and res["location"]["lat"] == 1.0
    assert res["iterations"][0]["render_url"].endswith(f"/jobs/{job_id}/renders/0")
    r = client.get(f"/jobs/{job_id}/renders/0")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert r.content == png
    assert client.get(f"/jobs/{job_id}/renders/5").status_code == 404
    assert client.get("/jobs/nosuchjob/state").status_code == 404


def test_gallery_summary_when_empty(client: TestClient) -> None:
    assert client.get("/gallery").json() == {"count": 0, "with_geo": 0, "extractor": None,
                                             "index_type": None}


def test_healthz_reports_db_and_broker(client: TestClient) -> None:
    r = client.get("/healthz")
    assert r.status_code == 200 and r.json() == {"status": "ok", "database": "ok",
                                                 "broker": "ok"}


def test_healthz_degraded_when_broker_is_down(tmp_path, db_url: str) -> None:  # type: ignore[no-untyped-def]
    from service.api.deps import TaskQueue
    from service.api.main import create_app
    from service.db import upgrade_database
    from service.jobs.celery_app import make_celery

    s = Settings(data_dir=tmp_path / "data", database_url=db_url,
                 broker_url="redis://127.0.0.1:1/0")  # nothing listens on port 1
    upgrade_database(s.resolved_database_url)
    with TestClient(create_app(s, TaskQueue(make_celery(s)))) as c:
        r = c.get("/healthz")
        assert r.status_code == 503 and r.json()["broker"].startswith("unreachable")
        # And a job cannot be queued: 503, with nothing left behind.
        assert _post(c, good_zip()).status_code == 503
        assert c.get("/jobs").json()["total"] == 0
        assert not any((s.jobs_dir).iterdir())


def test_admin_routes_need_the_token(client: TestClient) -> None:
    body = {"path": "/nowhere"}
    assert client.post("/admin/gallery/reindex", json=body).status_code == 401
    r = client.post("/admin/gallery/reindex", json=body, headers={"Authorization": "Bearer no"})
    assert r.status_code == 403
    ok = client.post("/admin/gallery/reindex", json=body,
                     headers={"Authorization": "Bearer s3cret"})
    assert ok.status_code == 202
    job = client.get(f"/jobs/{ok.json()['id']}").json()
    assert job["kind"] == "index_gallery" and job["options"]["path"] == "/nowhere"
    r = client.delete("/admin/gallery/tiles/nope", headers={"Authorization": "Bearer s3cret"})
    assert r.status_code == 404


def test_admin_routes_disabled_without_token(tmp_path, db_url: str) -> None:  # type: ignore[no-untyped-def]
    from service.api.main import create_app
    from service.db import upgrade_database

    s = Settings(data_dir=tmp_path / "data", database_url=db_url)
    upgrade_database(s.resolved_database_url)
    with TestClient(create_app(s)) as c:
        r = c.post("/admin/gallery/reindex", json={"path": "/x"},
                   headers={"Authorization": "Bearer anything"})
        assert r.status_code == 403 and "disabled" in r.json()["detail"]


def test_evaluation_post_is_idempotent_and_reads_back(tmp_path, db_url: str,  # type: ignore[no-untyped-def]
                                                      queue_name: str) -> None:
    from service.api.deps import TaskQueue
    from service.api.main import create_app
    from service.db import upgrade_database
    from service.jobs.celery_app import make_celery

    s = Settings(data_dir=tmp_path / "data", database_url=db_url, admin_token="s3cret",
                 datasets_dir=tmp_path / "datasets")
    upgrade_database(s.resolved_database_url)
    admin = {"Authorization": "Bearer s3cret"}
    body = {"dataset_path": "ds", "layout": "sues200", "heights": [150, 300]}
    with TestClient(create_app(s, TaskQueue(make_celery(s, queue=queue_name)))) as client:
        first = client.post("/evaluations", json=body, headers=admin)
        assert first.status_code == 202, first.text
        assert first.json()["dataset_path"] == str((tmp_path / "datasets" / "ds").resolve())
        again = client.post("/evaluations", json=body, headers=admin)
        assert again.status_code == 200 and again.json()["id"] == first.json()["id"]
        ev = client.get(f"/evaluations/{first.json()['id']}", headers=admin).json()
        assert ev["state"] == "planning" and ev["scenes"] == 0
        assert ev["options"]["heights"] == [150, 300]
        assert client.get("/evaluations/nope", headers=admin).status_code == 404


def test_openapi_documents_the_routes(client: TestClient) -> None:
    paths = client.get("/openapi.json").json()["paths"]
    assert {"/jobs", "/jobs/{job_id}", "/jobs/{job_id}/renders/{iteration}", "/gallery",
            "/healthz", "/evaluations", "/admin/gallery/reindex"} <= set(paths)
    assert "413" in paths["/jobs"]["post"]["responses"]


def test_api_never_imports_worker_tasks(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Checked in a fresh interpreter: other tests in this process import the pipeline. Once the
    app is built, the only ``worker`` modules loaded are the vocabulary the layer check allows
    the API (formats, the option table, errors), and of the jobs layer only the Celery app."""
    import subprocess
    import sys

    from tests.test_layers import VOCABULARY

    code = (
        "import sys\n"
        "from service.api.main import create_app\n"
        "create_app()\n"
        f"allowed = {sorted(VOCABULARY)!r}\n"
        "bad = sorted(m for m in sys.modules if (m.startswith('worker.') and m not in allowed)"
        " or (m.startswith('service.jobs.') and m != 'service.jobs.celery_app'))\n"
        "print(bad)\n"
        "sys.exit(1 if bad else 0)\n"
    )
    env = {**__import__("os").environ, "GEOLOC_DATA_DIR": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stdout + out.stderr
