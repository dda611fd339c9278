"""The result page in a real browser: Debian's chromium driven by Playwright's Python API.

A generated scene zip goes through the upload form of /ui/ to a real API process and a real
worker process (embedded SQLite database and broker); the test waits on the job page until the
job has finished, then checks that every image on it loaded, that the map shows the fix, and
that the console stayed clean, and saves a screenshot of the page.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from service.commands._process import stop_group

pytestmark = pytest.mark.slow

CHROMIUM = Path(os.environ.get("GEOLOC_TEST_CHROMIUM", "/usr/bin/chromium"))
IN_CI = os.environ.get("CI", "").lower() == "true"
# A copy for the people working on this machine (never from CI, which runs in a clean clone).
SCREENSHOT_COPY = Path(os.environ.get("UI_SCREENSHOT_COPY", "/work/notes/ui-screenshot.png"))
JOB_TIMEOUT_S = 900


def _require_browser() -> None:
    missing = []
    if not CHROMIUM.is_file():
        missing.append(f"{CHROMIUM} (apt-get install chromium)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        missing.append("the playwright package (pip install -e '.[dev]')")
    if missing:
        if IN_CI:
            pytest.fail(f"CI must run the browser test but lacks {', '.join(missing)}")
        pytest.skip(f"no browser to drive: missing {', '.join(missing)}")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Proc:
    """A `geoloc` subcommand in its own process group, logging to a file; always stopped."""

    def __init__(self, args: list[str], env: dict[str, str], log: Path) -> None:
        self.log = log
        self._fh = open(log, "ab")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen([sys.executable, "-m", "service.cli", *args], env=env,
                                     stdout=self._fh, stderr=subprocess.STDOUT,
                                     start_new_session=True)

    def wait_for(self, ready, timeout: float, what: str) -> None:  # type: ignore[no-untyped-def]
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if ready():
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.3)
        raise AssertionError(f"{what} did not start:\n{self.log.read_text()[-3000:]}")

    def stop(self) -> None:
        stop_group(self.proc)
        self._fh.close()


@pytest.fixture
def live_service(tmp_path: Path, indexed_town) -> Iterator[tuple[str, Path]]:  # type: ignore[no-untyped-def]
    """A synthetic town's gallery indexed into a fresh data dir, an API and a worker on it;
    yields the base URL and the scene zip to upload."""
    _require_browser()
    settings, scene = indexed_town
    zip_path = tmp_path / f"{scene.name}.zip"
    with zipfile.ZipFile(zip_path, "w") as zf:
        for p in sorted(scene.iterdir()):
            zf.write(p, p.name)

    env = _env(settings.data_dir)
    procs: list[Proc] = []
    try:
        worker = Proc(["worker"], env, tmp_path / "worker.log")
        procs.append(worker)
        base = _serve(env, tmp_path, procs)
        worker.wait_for(lambda: b" ready." in worker.log.read_bytes(), 60, "the worker")
        yield base, zip_path
    finally:
        _stop(procs)


def _env(data_dir: Path, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("GEOLOC_")}
    return {**env, "GEOLOC_DATA_DIR": str(data_dir), **extra}


def _serve(env: dict[str, str], tmp_path: Path, procs: list[Proc]) -> str:
    """A real API process (``geoloc serve``) on a free port, appended to ``procs``; its URL."""
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    api = Proc(["serve", "--port", str(port)], env, tmp_path / "api.log")
    procs.append(api)

    def api_up() -> bool:
        try:
            with urllib.request.urlopen(f"{base}/ui/", timeout=2) as r:
                return r.status == 200
        except OSError:
            return False

    api.wait_for(api_up, 60, "the API")
    return base


def _stop(procs: list[Proc]) -> None:
    for p in procs:
        p.stop()
    for p in procs:  # the logs tell what went wrong, when something did
        print(f"--- {p.log.name} (tail)\n{p.log.read_text()[-2000:]}")


def _watched_page(browser: Any, problems: list[str]) -> Any:
    """A page whose console errors and uncaught exceptions are appended to ``problems``."""
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}")
            if m.type == "error" else None)
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    return page


def test_upload_follow_and_see_the_answer(live_service: tuple[str, Path],
                                          tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright

    base, zip_path = live_service
    problems: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True,
                                     args=["--no-sandbox", "--disable-gpu"])
        try:
            page = _watched_page(browser, problems)
            page.on("requestfailed", lambda r: problems.append(f"request failed: {r.url}"))
            # Anything not served by our API would be a page loading from elsewhere.
            page.on("request", lambda r: None if r.url.startswith(base)
                    else problems.append(f"outside request: {r.url}"))

            page.goto(f"{base}/ui/")
            page.set_input_files("#file", str(zip_path))
            page.fill("input[name=views]", "20")
            page.fill("input[name=iterations]", "1")
            page.fill("input[name=splat_iterations]", "300")
            page.select_option("select[name=preset]", "cpu")
            page.click("#submit")
            page.wait_for_url(f"{base}/ui/jobs/*", timeout=60_000)
            job_id = page.url.rsplit("/", 1)[1]
            print(f"job {job_id}: {page.url}")
            # The page polls the job and reloads itself once it has finished.
            page.wait_for_selector("#status[data-terminal=yes]", timeout=JOB_TIMEOUT_S * 1000)
            page.wait_for_load_state("networkidle")
            state = page.inner_text("#state")
            reason = page.inner_text("#reason") if page.locator("#reason").count() else ""
            assert state == "succeeded", f"job {job_id} {state}: {reason}"

            images = page.evaluate("""() => Array.from(document.images).map(i => ({
                src: i.currentSrc || i.src, ok: i.complete && i.naturalWidth > 0,
                w: i.naturalWidth}))""")
            broken = [i["src"] for i in images if not i["ok"]]
            assert not broken, f"images not loaded: {broken}"
            kinds = {k: sum(k in i["src"] for i in images)
                     for k in ("/views/", "/renders/", "/gallery/tiles/", "/artefacts/match-")}
            print(f"{len(images)} images loaded: {kinds}")
            assert kinds["/views/"] == 20 and kinds["/renders/"] >= 2
            assert kinds["/gallery/tiles/"] >= 3 and kinds["/artefacts/match-"] >= 3

            # Each match picture is the verification itself: the count its caption prints is
            # the result's for that tile (what the next iteration, or the final re-rank, used).
            job = page.request.get(f"{base}/jobs/{job_id}").json()
            its = job["result"]["iterations"]
            shown = page.evaluate("""() => Array.from(
                document.querySelectorAll('.iteration')).map(it => ({
                    t: Number(it.dataset.iteration),
                    pics: Array.from(it.querySelectorAll('figure.match')).map(f => ({
                        tile: f.dataset.tile,
                        printed: Number(f.querySelector('.inliers').textContent),
                        alt: f.querySelector('img').alt}))}))""")
            checked = 0
            for row in shown:
                record = its[row["t"]]
                for pic in row["pics"]:
                    seen = record["match_views"][pic["tile"]]
                    assert pic["printed"] == seen["inliers"], (row["t"], pic, seen)
                    if row["t"] + 1 < len(its):  # the inliers the refinement acted on
                        nxt = its[row["t"] + 1]["inliers"]
                        assert pic["printed"] == nxt[pic["tile"]], (row["t"], pic, nxt)
                    assert seen["view"] in ("splat", "mosaic") and seen["extent_factor"] > 0
                    checked += 1
            assert checked >= 3, shown
            assert page.locator("img[alt^='ground mosaic T0']").count() == 1

            fix = page.locator("#map #fix")
            assert fix.count() == 1 and fix.is_visible()
            fb, mb = fix.bounding_box(), page.locator("#map").bounding_box()
            assert fb and mb
            assert mb["x"] <= fb["x"] and fb["x"] + fb["width"] <= mb["x"] + mb["width"]
            assert mb["y"] <= fb["y"] and fb["y"] + fb["height"] <= mb["y"] + mb["height"]
            assert page.locator("#map polygon.tile").count() >= 1
            assert page.locator("#downloads a[href$='result.geojson']").count() == 1

            shot = tmp_path / "ui-job.png"
            page.screenshot(path=str(shot), full_page=True)
            print(f"screenshot: {shot}")
            if not IN_CI and SCREENSHOT_COPY.parent.is_dir() \
                    and os.access(SCREENSHOT_COPY.parent, os.W_OK):
                shutil.copyfile(shot, SCREENSHOT_COPY)
                print(f"screenshot copied to {SCREENSHOT_COPY}")
            # The GeoJSON link the page offers answers with the fix.
            geo = page.request.get(f"{base}/jobs/{job_id}/result.geojson").json()
            assert geo["features"][0]["properties"]["kind"] == "fix"
        finally:
            browser.close()
    assert not problems, "\n".join(problems)



ADMIN_TOKEN = "s3cret-browser"
# (rank, rank per iteration T=0.., seconds from claim to finish) of the scenes a worker finished
FINISHED = {"a": (1, [2, 1, 1], 60), "b": (1, [1, 1, 1], 120), "c": (2, [None, 3, 2], 90)}


def _store_evaluation(url: str) -> str:
    """Eight scenes of one evaluation, written through the workers' own calls: three
    finished with their per-iteration ranks, one as stored before those were kept (no ranks,
    no start time), one failed after 30 s, one running for 10 minutes, two queued."""
    from datetime import timedelta

    from sqlalchemy import select, update

    from service.crud import evaluations as crud
    from service.db import session_scope
    from service.models.base import utcnow
    from service.models.evaluations import EvaluationScene as Row

    with session_scope(url) as s:
        ev, _ = crud.get_or_create_evaluation(session=s, dataset_path="/d", layout="sues200",
                                              options={})
        ev_id = ev.id
        crud.add_scenes(session=s, evaluation_id=ev_id,
                        scenes=[crud.SceneRow(n, "/d", "t1", {}) for n in "abcdefgh"])
    with session_scope(url) as s:
        pk = dict(s.execute(select(Row.scene_id, Row.id).where(Row.evaluation_id == ev_id)).all())

    def claim(name: str) -> crud.SceneClaim:
        with session_scope(url) as s:
            c = crud.claim_scene(session=s, scene_pk=pk[name], stale_after=timedelta(minutes=1))
        assert c is not None
        return c

    for name, (rank, ranks, _) in [*FINISHED.items(), ("d", (1, None, 0))]:
        c = claim(name)
        with session_scope(url) as s:
            crud.finish_scene(session=s, claim=c, rank=rank, ap=1.0 if rank == 1 else 0.25,
                              error_m=None, ranking=["t1"], iteration_ranks=ranks)
    c = claim("e")
    with session_scope(url) as s:
        # failed for good (the default allows one retry of a failed attempt)
        crud.fail_scene(session=s, claim=c, error="PipelineError: SfM registered 1 view",
                        max_failures=1)
    claim("f")
    now = utcnow()  # the measured times: finished a minute ago after their seconds
    with session_scope(url) as s:
        for name, took in [*((n, v[2]) for n, v in FINISHED.items()), ("e", 30)]:
            s.execute(update(Row).where(Row.id == pk[name]).values(
                started_at=now - timedelta(seconds=60 + took),
                finished_at=now - timedelta(seconds=60)))
        s.execute(update(Row).where(Row.id == pk["d"]).values(started_at=None))
        s.execute(update(Row).where(Row.id == pk["f"]).values(
            started_at=now - timedelta(minutes=10)))
    return ev_id


@pytest.fixture
def live_evaluation(tmp_path: Path) -> Iterator[tuple[str, str]]:
    """A real API process over a database holding a half-done evaluation; its URL and id."""
    _require_browser()
    from service.config import Settings
    from service.db import upgrade_database

    settings = Settings(data_dir=tmp_path / "data")
    upgrade_database(settings.resolved_database_url)
    ev_id = _store_evaluation(settings.resolved_database_url)
    procs: list[Proc] = []
    try:
        yield _serve(_env(settings.data_dir, GEOLOC_ADMIN_TOKEN=ADMIN_TOKEN), tmp_path,
                     procs), ev_id
    finally:
        _stop(procs)


SHOWN_JS = """() => {
  const text = (id) => document.getElementById(id).textContent.trim();
  const cells = (sel) => Array.from(document.querySelectorAll(sel),
                                    (c) => c.textContent.trim());
  return {done: text("n-done"), failed: text("n-failed"), running: text("n-running"),
          queued: text("n-queued"), eta: text("eta"), r1: text("r1-so-far"),
          heads: cells("#r1-per-iteration th"), values: cells("#r1-per-iteration td"),
          note: text("r1-per-iteration-note")};
}"""


def test_evaluation_page_shows_progress_eta_and_r1_per_iteration(
    live_evaluation: tuple[str, str], tmp_path: Path,
) -> None:
    from playwright.sync_api import sync_playwright

    base, ev_id = live_evaluation
    problems: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True,
                                     args=["--no-sandbox", "--disable-gpu"])
        try:
            page = _watched_page(browser, problems)
            page.goto(f"{base}/ui/evaluations/{ev_id}")
            # read at once: a running evaluation's page reloads itself every 3 s
            shown = page.evaluate(SHOWN_JS)
            assert page.locator("#r1-per-iteration").is_visible()
            shot = tmp_path / "ui-evaluation.png"
            page.screenshot(path=str(shot), full_page=True)
            print(f"screenshot: {shot}\nshown: {shown}")
            api = page.request.get(f"{base}/evaluations/{ev_id}",
                                   headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}).json()
        finally:
            browser.close()
    assert not problems, "\n".join(problems)
    c = api["counts"]
    assert [shown[k] for k in ("done", "failed", "running", "queued")] == [
        str(c["succeeded"]), str(c["failed"]), str(c["running"]), str(c["pending"])] == [
        "4", "1", "1", "2"]
    # R@1 so far: a, b and d of the four succeeded scenes
    assert shown["r1"] == f"{api['metrics']['R@1']:.1f}%" == "75.0%"
    # per iteration over a, b, c (d has no stored ranks): T=0 only b, then a and b
    per_it = api["r1_per_iteration"]
    assert shown["heads"] == ["T=0", "T=1", "T=2", "final"]
    assert shown["values"] == [f"{v:.1f}%" for v in [*per_it["values"], per_it["final"]]] == [
        "33.3%", "66.7%", "66.7%", "66.7%"]
    assert "Over 3 succeeded scenes (left out as unknown: 1 stored without" in shown["note"]
    # mean of 60, 120, 90, 30 s is 75 s; f, 10 min in, is overdue; 2 queued x 75 s on 1 worker
    assert api["eta"]["seconds"] == pytest.approx(150.0) and shown["eta"] == "2 min 30 s"


def test_with_keys_required_the_pages_sign_in_and_upload_with_the_cookie(
        tmp_path: Path) -> None:
    """Production settings in a real browser: /ui/ sends to the sign-in, the key becomes a
    cookie, the upload form's POST /jobs and the job page's polling ride on it, sign-out ends
    it. No worker: the job stays queued."""
    _require_browser()
    import cv2
    import numpy as np
    from playwright.sync_api import sync_playwright

    from service.config import Settings
    from service.crud.clients import create_client
    from service.db import session_scope, upgrade_database

    settings = Settings(data_dir=tmp_path / "data")
    upgrade_database(settings.resolved_database_url)
    with session_scope(settings.resolved_database_url) as s:
        _, key = create_client(session=s, name="pilot")
    scene = tmp_path / "scene.zip"
    rng = np.random.default_rng(0)
    with zipfile.ZipFile(scene, "w") as zf:
        for i in range(3):
            ok, png = cv2.imencode(".png", rng.integers(0, 255, (256, 256, 3), np.uint8))
            zf.writestr(f"view{i}.png", png.tobytes())
    procs: list[Proc] = []
    problems: list[str] = []
    denied: list[str] = []
    try:
        base = _serve(_env(settings.data_dir, GEOLOC_ADMIN_TOKEN=ADMIN_TOKEN,
                           GEOLOC_REQUIRE_API_KEYS="true"), tmp_path, procs)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True,
                                         args=["--no-sandbox", "--disable-gpu"])
            try:
                page = _watched_page(browser, problems)
                page.on("response", lambda r: denied.append(f"{r.status} {r.url}")
                        if r.status in (401, 403) else None)
                page.goto(f"{base}/ui/")
                assert page.url == f"{base}/ui/login?next=/ui/"
                page.fill("#key", key)
                page.click("#sign-in")
                page.wait_for_url(f"{base}/ui/")
                assert page.locator("#sign-out").is_visible()
                assert not [c for c in page.context.cookies() if c["name"] == "geoloc_key"
                            and not (c["httpOnly"] and c["sameSite"] == "Strict")]
                assert page.evaluate("document.cookie") == ""  # no script sees the key

                page.set_input_files("#file", str(scene))
                page.click("#submit")
                page.wait_for_url(f"{base}/ui/jobs/*", timeout=30_000)
                page.wait_for_timeout(2500)  # the page polls /jobs/{id}/state each second
                assert page.inner_text("#state") == "queued"
                page.click("#sign-out")
                page.wait_for_url(f"{base}/ui/login")
                page.goto(f"{base}/ui/")
                assert page.url.startswith(f"{base}/ui/login")
            finally:
                browser.close()
    finally:
        _stop(procs)
    assert not denied, denied
    assert not problems, "\n".join(problems)
