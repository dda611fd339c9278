"""The /ui pages and the read-only artefact routes on a stored job (no browser, no worker).

The stored job is what the job runner keeps: a LocalizationResult post-processed by the runner's
own ``_annotate`` (tile coordinates from the gallery table) over the pipeline's match pictures,
its renders and files.
"""

from __future__ import annotations

import io
import re
import uuid
import zipfile
from collections.abc import Iterator
from datetime import timedelta
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from rfc7946 import validate_rfc7946

from service.config import Settings
from service.crud import jobs as crud
from service.db import session_scope
from service.models.gallery import GalleryTile
from service.models.jobs import JobResult
from worker.result import GeoFix, IterationRecord, LocalizationResult, TileScore

LAT0, LON0 = 30.52, 114.36


def _png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", rgb[..., ::-1])
    assert ok
    return buf.tobytes()


@pytest.fixture(scope="module")
def images() -> dict[str, np.ndarray]:
    """Synthetic tiles, renders and views of one town (rendered once per module)."""
    from worker.synth import make_town, render_topdown

    town = make_town(3)
    out = {tid: render_topdown(town, xy, 240.0, 256) for tid, xy in CENTRES.items()}
    for i in range(3):
        out[f"view{i}"] = render_topdown(town, (10.0 * i, 5.0), 200.0, 128)
    for t in (0, 1):
        out[f"T{t}"] = render_topdown(town, (14.0 - 7 * t, -9.0), 240.0, 256, yaw_deg=12.0)
    return out


CENTRES = {"t0": (0.0, 0.0), "t1": (240.0, 0.0), "t2": (0.0, -240.0), "t3": (500.0, 500.0)}


@pytest.fixture
def stored_job(ui_settings: Settings, tmp_path: Path, images: dict[str, np.ndarray]) -> str:
    from service.jobs.runner import _annotate, _artefacts

    tiles_dir = tmp_path / "tiles"
    tiles_dir.mkdir()
    with session_scope(ui_settings.resolved_database_url) as s:
        for row, (tid, (x, y)) in enumerate(CENTRES.items()):
            path = tiles_dir / f"{tid}.png"
            cv2.imwrite(str(path), images[tid][..., ::-1])
            s.add(GalleryTile(tile_id=tid, source_path=str(path), lat=LAT0 + y / 111_000,
                              lon=LON0 + x / 96_000, extent_m=240.0,
                              rotation=15.0 if tid == "t1" else None,
                              extractor_id="offline-test", vector_row=row))
    job_id = uuid.uuid4().hex
    job_dir = ui_settings.jobs_dir / job_id
    (job_dir / "images").mkdir(parents=True)
    names = []
    for i in range(3):
        name = f"view{i}.png"
        cv2.imwrite(str(job_dir / "images" / name), images[f"view{i}"][..., ::-1])
        names.append(name)
    renders = {}
    for t in (0, 1):
        rgb = images[f"T{t}"]
        (job_dir / "renders").mkdir(exist_ok=True)
        cv2.imwrite(str(job_dir / "renders" / f"T{t}.png"), rgb[..., ::-1])
        renders[t] = _png(rgb)
    (job_dir / "recon" / "splats").mkdir(parents=True)
    (job_dir / "recon" / "splats" / "point_cloud.ply").write_bytes(b"ply\nformat binary\n")
    model = job_dir / "recon" / "sfm" / "model"
    model.mkdir(parents=True)
    for n in ("cameras.bin", "images.bin", "points3D.bin"):
        (model / n).write_bytes(n.encode() * 3)
    ranking = [TileScore("t0", 0.91), TileScore("t2", 0.74), TileScore("t1", 0.70),
               TileScore("t3", 0.52), TileScore("gone", 0.3)]
    options = {"views": 3, "iterations": 1, "min_inliers": 15}
    last = _verified_record(
        IterationRecord(1, ranking, {}, {}, "renders/T1.png", accepted=["t0"]),
        images, job_dir, min_inliers=15)
    result = LocalizationResult(
        "full", ranking, GeoFix(LAT0 - 0.00008, LON0 + 0.00015, 6.5),
        [IterationRecord(0, [ranking[i] for i in (3, 0, 4, 1, 2)], {}, {}, "renders/T0.png"),
         last], {"train_s": 1.0}, ["a note"])
    result = _annotate(result, options, ui_settings)
    with session_scope(ui_settings.resolved_database_url) as s:
        crud.create_job(session=s, job_id=job_id, kind="localize", options=options, images=names)
    with session_scope(ui_settings.resolved_database_url) as s:
        claim = crud.claim_job(session=s, job_id=job_id, worker="test", max_attempts=3,
                               stale_after=timedelta(seconds=20))
        assert claim is not None
    with session_scope(ui_settings.resolved_database_url) as s:
        crud.finish_job(session=s, claim=claim, renders=renders, result=JobResult(
            mode="full", top_tile_id="t0", top_score=0.91, lat=result.location.lat,
            lon=result.location.lon, uncertainty_m=6.5, payload=result.to_json(),
            artefacts=_artefacts(job_dir)))
    return job_id


def _verified_record(record: IterationRecord, images: dict[str, np.ndarray], job_dir: Path,
                     min_inliers: int) -> IterationRecord:
    """The record after the pipeline's verification of its render against t0-t3 (real SIFT
    matches) and the pictures of that verification, as ``localize_scene`` leaves it."""
    from dataclasses import replace

    from worker.localize.match_picture import verification_pictures
    from worker.localize.matching_verification import (
        MatchingConfig,
        extract_local_features,
        match_features,
    )
    from worker.localize.refinement import IterationState, Verification
    from worker.render_types import Render
    from worker.virtual_camera import VirtualCamera

    cfg = MatchingConfig(min_inliers=min_inliers)
    cam = VirtualCamera(np.eye(4), (0.0, 0.0), 0.0, 240.0, 240.0, 100.0)
    render = Render(images["T1"], np.ones(images["T1"].shape[:2], bool))
    feats = extract_local_features(render.image, render.mask, cfg)
    checks = []
    for tid in ("t0", "t2", "t1", "t3"):
        m = match_features(feats, extract_local_features(images[tid], None, cfg, tile=True), cfg)
        ok = m.accepted(cfg)
        checks.append(Verification(tid, m, camera=cam if tid == "t0" and ok else None,
                                   view=cam, verified=ok))
    state = IterationState(1, cam, render, np.zeros(4, np.float32), [], checks=checks)
    record = replace(record, inliers={**{v.tile_id: v.match.inliers for v in checks}, "gone": 0})
    return verification_pictures(state, record, lambda t: images[t], job_dir, cfg)


def test_runner_annotation_stores_coordinates_and_match_pictures(
    stored_job: str, ui_client: TestClient, ui_settings: Settings
) -> None:
    job = ui_client.get(f"/jobs/{stored_job}").json()
    top = job["result"]["ranking"][0]
    assert top["tile_id"] == "t0" and top["lat"] == pytest.approx(LAT0)
    assert top["lon"] == pytest.approx(LON0) and top["extent_m"] == 240.0
    by_id = {t["tile_id"]: t for t in job["result"]["ranking"]}
    assert by_id["t1"]["rotation_deg"] == 15.0 and by_id["gone"]["lat"] is None
    stored = LocalizationResult.from_json(_payload(ui_settings, stored_job))
    it = stored.iterations[1]
    pics = it.match_pictures
    assert sorted(pics) == ["t0", "t1", "t2"]  # the top 3 of that iteration's ranking
    img = cv2.imread(str(ui_settings.jobs_dir / stored_job / pics["t0"]))
    assert img is not None and img.shape[1] > 500
    # What each picture shows is the verification's own count, view and extent.
    assert it.match_views["t0"]["inliers"] == it.inliers["t0"] >= 15
    assert it.match_views["t0"] | {"view": "splat", "extent_factor": 1.0, "accepted": True} \
        == it.match_views["t0"]


def _payload(settings: Settings, job_id: str) -> dict:
    with session_scope(settings.resolved_database_url) as s:
        return dict(s.query(JobResult.payload).filter_by(job_id=job_id).one()[0])


def test_geojson_route(stored_job: str, ui_client: TestClient) -> None:
    r = ui_client.get(f"/jobs/{stored_job}/result.geojson")
    assert r.status_code == 200 and r.headers["content-type"] == "application/geo+json"
    doc = r.json()
    validate_rfc7946(doc)
    fix, *tiles = doc["features"]
    assert fix["geometry"]["coordinates"] == pytest.approx([LON0 + 0.00015, LAT0 - 0.00008])
    assert [t["properties"]["tile_id"] for t in tiles] == ["t0", "t2", "t1", "t3"]
    assert tiles[0]["properties"]["inliers"] >= 15 and tiles[0]["properties"]["accepted"]
    assert doc["omitted_tiles"] == [{"tile_id": "gone", "reason": "no geo-reference"}]


def test_artefacts_are_listed_and_served(stored_job: str, ui_client: TestClient,
                                         ui_settings: Settings) -> None:
    listing = ui_client.get(f"/jobs/{stored_job}/artefacts").json()
    assert {"splat-point_cloud.ply", "colmap-model.zip", "render-T0.png", "render-T1.png",
            "match-T1-1.png"} <= set(listing)
    job_dir = ui_settings.jobs_dir / stored_job
    r = ui_client.get(f"/jobs/{stored_job}/artefacts/splat-point_cloud.ply")
    assert r.status_code == 200
    assert r.content == (job_dir / "recon/splats/point_cloud.ply").read_bytes()
    assert "attachment" in r.headers["content-disposition"]
    r = ui_client.get(f"/jobs/{stored_job}/artefacts/colmap-model.zip")
    with zipfile.ZipFile(io.BytesIO(r.content)) as zf:
        assert sorted(zf.namelist()) == ["colmap-model/cameras.bin", "colmap-model/images.bin",
                                         "colmap-model/points3D.bin"]
        assert zf.read("colmap-model/cameras.bin") == b"cameras.bin" * 3
    r = ui_client.get(f"/jobs/{stored_job}/artefacts/match-T1-1.png")
    assert r.status_code == 200 and r.content[:4] == b"\x89PNG"


@pytest.mark.parametrize("name", [
    "..%2F..%2Fgeoloc.sqlite3", "render-T0.png%2F..%2F..%2Fx.png", ".hidden.png",
    "render-T9.png", "images.bin", "..%2F..", "render-T0.PNG", "a%00.png",
])
def test_artefact_names_are_validated(stored_job: str, ui_client: TestClient, name: str) -> None:
    r = ui_client.get(f"/jobs/{stored_job}/artefacts/{name}")
    assert r.status_code in (404, 422), (name, r.status_code)
    assert b"sqlite" not in r.content[:16]


def test_bad_ids_and_unfinished_jobs(ui_client: TestClient, ui_settings: Settings) -> None:
    assert ui_client.get("/jobs/NOT-AN-ID/result.geojson").status_code == 422
    assert ui_client.get(f"/jobs/{uuid.uuid4().hex}/result.geojson").status_code == 404
    job_id = uuid.uuid4().hex
    with session_scope(ui_settings.resolved_database_url) as s:
        crud.create_job(session=s, job_id=job_id, kind="localize", options={})
    r = ui_client.get(f"/jobs/{job_id}/artefacts/render-T0.png")
    assert r.status_code == 409 and "queued" in r.json()["detail"]
    assert ui_client.get(f"/jobs/{job_id}/views/0").status_code == 404
    assert ui_client.get("/gallery/tiles/nope/image").status_code == 404


def test_views_and_tile_images(stored_job: str, ui_client: TestClient) -> None:
    r = ui_client.get(f"/jobs/{stored_job}/views/1", params={"size": 64})
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert r.headers["content-type"] == "image/jpeg" and max(img.shape[:2]) == 64
    assert ui_client.get(f"/jobs/{stored_job}/views/3").status_code == 404
    r = ui_client.get("/gallery/tiles/t2/image", params={"size": 100})
    assert cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR).shape == (100, 100, 3)


def test_job_page_shows_the_answer(stored_job: str, ui_client: TestClient) -> None:
    r = ui_client.get(f"/ui/jobs/{stored_job}")
    assert r.status_code == 200 and "default-src 'none'" in r.headers["content-security-policy"]
    html = r.text
    assert 'id="map"' in html and 'id="fix"' in html and 'id="scale-bar"' in html
    assert html.count('class="tile') == 4  # the geo-referenced tiles of the ranking
    assert "accepted</span>" in html and "rejected</span>" in html
    assert "a note" in html
    # Every image and link the page names is served by the API itself.
    srcs = re.findall(r'(?:src|href)="(/[^"]+)"', html)
    assert not re.search(r'(?:src|href)="(?:https?:)?//', html)
    assert any("/artefacts/match-T1-1.png" in s for s in srcs)
    for src in set(srcs):
        resp = ui_client.get(src.replace("&amp;", "&"))
        assert resp.status_code == 200, src


def test_jobs_page_404_and_failed_reason(ui_client: TestClient, ui_settings: Settings) -> None:
    job_id = uuid.uuid4().hex
    with session_scope(ui_settings.resolved_database_url) as s:
        crud.create_job(session=s, job_id=job_id, kind="localize", options={})
    with session_scope(ui_settings.resolved_database_url) as s:
        claim = crud.claim_job(session=s, job_id=job_id, worker="test", max_attempts=3,
                               stale_after=timedelta(seconds=20))
    with session_scope(ui_settings.resolved_database_url) as s:
        crud.fail_job(session=s, claim=claim, error="PipelineError: 2 readable image(s) <b>")
    page = ui_client.get("/ui/")
    assert page.status_code == 200 and 'id="upload"' in page.text and job_id[:8] in page.text
    r = ui_client.get(f"/ui/jobs/{job_id}")
    assert "Failed: PipelineError: 2 readable image(s) &lt;b&gt;" in r.text  # escaped
    for url in (f"/ui/jobs/{uuid.uuid4().hex}", "/ui/jobs/..%2F..", "/ui/evaluations/x"):
        r = ui_client.get(url)
        assert r.status_code == 404 and 'id="not-found"' in r.text, url
    assert ui_client.get("/ui/static/app.js").status_code == 200
    assert ui_client.get("/ui/static/..%2Fmain.py").status_code == 404


def test_evaluation_page(ui_client: TestClient, ui_settings: Settings) -> None:
    from service.crud import evaluations as ev_crud
    from service.models.evaluations import EvaluationScene

    with session_scope(ui_settings.resolved_database_url) as s:
        ev, _ = ev_crud.get_or_create_evaluation(session=s, dataset_path="/d", layout="sues200",
                                                 options={})
        ev_id = ev.id
        ev_crud.add_scenes(session=s, evaluation_id=ev_id, scenes=[
            ev_crud.SceneRow(f"s{i}", "/d", f"t{i}", {}) for i in range(4)])
    with session_scope(ui_settings.resolved_database_url) as s:
        for i, sc in enumerate(s.query(EvaluationScene).order_by(EvaluationScene.scene_id)):
            if i < 3:
                sc.state, sc.rank, sc.ap, sc.error_m = "succeeded", [1, 3, None][i], 0.5, 10.0 * i
    r = ui_client.get(f"/ui/evaluations/{ev_id}")
    assert r.status_code == 200
    assert 'id="metrics"' in r.text and 'id="cdf"' in r.text and 'id="recall"' in r.text
    assert "R@1 33.3%" in r.text and "R@5 66.7%" in r.text


def test_result_says_what_produced_it(stored_job: str, ui_settings: Settings) -> None:
    stored = LocalizationResult.from_json(_payload(ui_settings, stored_job))
    assert stored.schema_version == 3 and stored.extractor_id == "offline-test"
    assert stored.options["min_inliers"] == 15 and stored.options["views"] == 3
    from worker.options import DEFAULTS

    # the effective value, not only what was asked
    assert stored.options["top_k"] == DEFAULTS["top_k"]
    from worker.result import package_version

    assert stored.package_version == package_version() == "0.1.0"


# --- With API keys required (production): the pages sign in and show what the API would. ---


@pytest.fixture
def keyed_ui(ui_settings: Settings, stored_job: str) -> Iterator[tuple[TestClient, str, str]]:
    """The stored job owned by client "a"; an API that requires keys over the same data; the
    keys of "a" and of another client "b"."""
    from service.api.deps import TaskQueue
    from service.api.main import create_app
    from service.crud.clients import create_client
    from service.jobs.celery_app import make_celery
    from service.models.jobs import Job

    keyed = Settings(data_dir=ui_settings.data_dir, admin_token="s3cret", require_api_keys=True)
    with session_scope(keyed.resolved_database_url) as s:
        a, key_a = create_client(session=s, name="a")
        _, key_b = create_client(session=s, name="b")
        s.flush()
        s.get(Job, stored_job).client_id = a.id
    app = create_app(keyed, TaskQueue(make_celery(keyed, queue="geoloc-ui-keyed")))
    with TestClient(app, follow_redirects=False) as c:
        yield c, key_a, key_b


def _sign_in(c: TestClient, key: str, next_page: str = "/ui/", **headers: str):  # type: ignore[no-untyped-def]
    return c.post("/ui/login", content=f"key={key}&next={next_page}",
                  headers={"Content-Type": "application/x-www-form-urlencoded", **headers})


def test_keyed_pages_and_files_need_a_signed_in_owner(
        keyed_ui: tuple[TestClient, str, str], stored_job: str) -> None:
    c, key_a, key_b = keyed_ui
    page = f"/ui/jobs/{stored_job}"
    r = c.get(page)
    assert r.status_code == 303 and r.headers["location"] == f"/ui/login?next={page}"
    assert c.get("/ui/").headers["location"] == "/ui/login?next=/ui/"
    files = [f"/jobs/{stored_job}/result.geojson", f"/jobs/{stored_job}/artefacts",
             f"/jobs/{stored_job}/artefacts/render-T1.png", f"/jobs/{stored_job}/views/0",
             "/gallery/tiles/t0/image"]
    assert [c.get(u).status_code for u in files] == [401] * 5
    assert c.get("/ui/login").status_code == 200

    r = _sign_in(c, "gk_not-a-key", page)
    assert r.status_code == 401 and "unknown or revoked key" in r.text
    assert "geoloc_key" not in c.cookies

    r = _sign_in(c, key_b, page)  # another client: its pages do not show a's job
    assert r.status_code == 303 and r.headers["location"] == page
    assert "httponly" in r.headers["set-cookie"].lower()
    assert "samesite=strict" in r.headers["set-cookie"].lower()
    assert stored_job not in c.get("/ui/").text
    assert c.get(page).status_code == 404
    assert [c.get(u).status_code for u in files[:4]] == [404] * 4
    assert c.get(files[4]).status_code == 200  # gallery tiles: any signed-in caller

    c.cookies.clear()
    assert _sign_in(c, key_a).status_code == 303
    assert stored_job in c.get("/ui/").text and 'id="sign-out"' in c.get("/ui/").text
    r = c.get(page)
    assert r.status_code == 200 and "t0" in r.text
    assert [c.get(u).status_code for u in files] == [200] * 5
    assert c.get(files[3]).headers["cache-control"].startswith("private")
    assert c.get(f"/jobs/{stored_job}/renders/1").headers["cache-control"].startswith("private")
    assert c.get(page).headers["cache-control"] == "no-store"  # not shown after sign-out
    with_bearer = TestClient(c.app, follow_redirects=False)  # the API's own way in, no cookie
    assert with_bearer.get(files[0], headers={"Authorization": f"Bearer {key_a}"}
                           ).status_code == 200

    r = c.post("/ui/logout")
    assert r.status_code == 303 and "geoloc_key" not in c.cookies
    assert c.get(page).status_code == 303


def test_keyed_sign_in_refuses_other_sites_and_foreign_redirects(
        keyed_ui: tuple[TestClient, str, str]) -> None:
    c, key_a, _ = keyed_ui
    assert _sign_in(c, key_a, **{"Sec-Fetch-Site": "cross-site"}).status_code == 403
    # A browser without Fetch Metadata: its Origin decides.
    assert _sign_in(c, key_a, Origin="http://evil.example").status_code == 403
    assert "geoloc_key" not in c.cookies
    assert _sign_in(c, key_a, Origin="http://testserver").status_code == 303
    assert c.post("/ui/logout", headers={"Sec-Fetch-Site": "cross-site"}).status_code == 403
    assert "geoloc_key" in c.cookies  # another site cannot sign the viewer out either
    c.cookies.clear()
    for target in ("//evil.example/ui/", "https://evil.example/", "/ui//evil", "/jobs"):
        assert _sign_in(c, key_a, target).headers["location"] == "/ui/"
    # Signed in, a write another site's page makes the browser send is refused (CSRF).
    r = c.post("/jobs", files={"file": ("s.zip", b"PK", "application/zip")},
               headers={"Sec-Fetch-Site": "cross-site"})
    assert r.status_code == 403 and "this site's own pages" in r.json()["detail"]


def test_keyed_evaluation_pages_are_the_admins(keyed_ui: tuple[TestClient, str, str],
                                               ui_settings: Settings) -> None:
    from service.crud import evaluations as ev_crud

    c, key_a, _ = keyed_ui
    with session_scope(ui_settings.resolved_database_url) as s:
        ev, _ = ev_crud.get_or_create_evaluation(session=s, dataset_path="/d", layout="sues200",
                                                 options={})
        page = f"/ui/evaluations/{ev.id}"
    _sign_in(c, key_a)
    assert c.get(page).status_code == 404
    c.cookies.clear()
    _sign_in(c, "s3cret")
    assert c.get(page).status_code == 200
