"""Workers on other hosts: the database (and the broker) is the only shared state. Job images
and the gallery travel through SQL; each process has a data folder of its own."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import update
from svc_helpers import good_zip, tiny_town, wait_for

from service.api.deps import TaskQueue
from service.api.main import create_app
from service.config import Settings
from service.crud import jobs as crud
from service.db import session_scope, upgrade_database
from service.jobs import sync as job_io
from service.jobs.celery_app import make_celery
from service.jobs.runner import run_job
from service.models.gallery import GallerySnapshot
from service.models.jobs import KIND_INDEX_GALLERY

pytestmark = pytest.mark.services
JOB_OPTIONS = '{"views": 20, "iterations": 1, "splat_iterations": 60}'


@pytest.fixture(scope="module")
def town(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, bytes]:
    return tiny_town(tmp_path_factory.mktemp("town"))


def _hosts(tmp_path: Path, db_url: str, broker_url: str | None = None) -> dict[str, Settings]:
    hosts = {name: Settings(data_dir=tmp_path / name, database_url=db_url, broker_url=broker_url,
                            admin_token="s3cret") for name in ("api", "indexer", "worker")}
    upgrade_database(db_url)
    return hosts


def _index_on(host: Settings, gallery_src: Path) -> None:
    with session_scope(host.resolved_database_url) as s:
        crud.create_job(session=s, job_id="ix", kind=KIND_INDEX_GALLERY,
                        options={"path": str(gallery_src), "layout": "university1652"})
    assert run_job("ix", host) == "succeeded"


def test_inputs_and_gallery_snapshot_travel_through_sql(tmp_path: Path, db_url: str,
                                                        town, queue_name: str) -> None:  # type: ignore[no-untyped-def]
    hosts = _hosts(tmp_path, db_url)
    src = tmp_path / "gallery-src"
    shutil.copytree(town[0], src)
    _index_on(hosts["indexer"], src)
    assert job_io.local_version(hosts["indexer"]) == 1  # the publisher holds what it published
    shutil.rmtree(src)  # tile images now only in the snapshot

    worker = hosts["worker"]
    assert job_io.sync_gallery(worker) == 1
    for name in ("vectors.f32", "index.faiss", "manifest.json"):
        assert (worker.gallery_dir / name).read_bytes() == (
            hosts["indexer"].gallery_dir / name).read_bytes()
    from service.jobs.gallery import open_gallery

    g = open_gallery(worker)
    assert len(g) == 6 and all(g.image_path(t).is_file() for t in g.tile_ids())
    assert all(g.image_path(t).is_relative_to(worker.gallery_dir) for t in g.tile_ids())
    assert job_io.sync_gallery(worker) == 1  # up to date: nothing fetched

    # A snapshot that fails its checksum is refused, and the local copy stays as it was.
    with session_scope(db_url) as s:
        s.execute(update(GallerySnapshot).values(sha256=hashlib.sha256(b"x").hexdigest()))
    (worker.gallery_dir / "snapshot.json").write_text(json.dumps({"version": 0}))
    with pytest.raises(job_io.SnapshotError, match="SHA-256"):
        job_io.sync_gallery(worker)
    assert (worker.gallery_dir / "index.faiss").is_file()

    # Job images: stored by the API, written into the worker's own folder.
    with TestClient(create_app(hosts["api"], TaskQueue(make_celery(hosts["api"],
                                                                   queue=queue_name)))) as c:
        r = c.post("/jobs", files={"file": ("s.zip", good_zip(), "application/zip")})
        job_id = r.json()["id"]
        assert c.get("/gallery").json()["index_type"] is not None  # from the snapshot
    api_images = hosts["api"].jobs_dir / job_id / "images"
    images = job_io.ensure_inputs(worker, job_id)
    assert images == worker.jobs_dir / job_id / "images"
    assert sorted(p.name for p in images.iterdir()) == sorted(p.name for p in api_images.iterdir())
    assert all((images / p.name).read_bytes() == p.read_bytes() for p in api_images.iterdir())
    # Once the job is over, its images leave the database.
    from service.crud.transfer import input_names

    with session_scope(db_url) as s:
        assert len(input_names(session=s, job_id=job_id)) == 4
        assert crud.cancel_job(session=s, job_id=job_id)
    with session_scope(db_url) as s:
        assert input_names(session=s, job_id=job_id) == []


@pytest.mark.slow
def test_job_runs_on_a_worker_with_its_own_data_folder(
        tmp_path: Path, fresh_pg_url: str, redis_url: str, queue_name: str, start_worker,
        town) -> None:  # type: ignore[no-untyped-def]
    """Redis + PostgreSQL, three data folders (API, indexer, worker): the job succeeds and the
    API serves its render, with no file of the API host read by the worker."""
    hosts = _hosts(tmp_path, fresh_pg_url, redis_url)
    src = tmp_path / "gallery-src"
    shutil.copytree(town[0], src)
    _index_on(hosts["indexer"], src)
    shutil.rmtree(src)
    start_worker(hosts["worker"], queue_name)
    api = hosts["api"]
    with TestClient(create_app(api, TaskQueue(make_celery(api, queue=queue_name)))) as c:
        r = c.post("/jobs", files={"file": ("s.zip", town[1], "application/zip")},
                   data={"options": JOB_OPTIONS})
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        shutil.rmtree(api.jobs_dir / job_id)  # the API host's copy is not the worker's
        job = wait_for(c, job_id, ("succeeded", "failed"), timeout=600)
        assert job["state"] == "succeeded", job
        render = job["result"]["iterations"][0]["render_url"]
        assert render
        png = c.get(render[render.index("/jobs/"):])
        assert png.status_code == 200 and png.content.startswith(b"\x89PNG")
    assert (hosts["worker"].gallery_dir / "snapshot.json").is_file()
    assert (hosts["worker"].jobs_dir / job_id / "images").is_dir()
    assert not api.gallery_dir.exists()
    from service.crud.transfer import input_names

    with session_scope(fresh_pg_url) as s:
        assert input_names(session=s, job_id=job_id) == []  # dropped once it succeeded
