"""The fuzz cases of :mod:`fuzz_strategies` against the real API and the real worker-side steps;
shared by tests/service/test_fuzz_inputs.py and bench/fuzz_inputs.py.

One in-process app (FastAPI's TestClient, server exceptions answered as 500s, not raised) on a
SQLite database. The only stand-in is at the queue boundary: :class:`StoredQueue` records the
task a route sends instead of handing it to Celery, so jobs and evaluations are stored and
queued but never executed. For each accepted case the harness then runs, as a worker on another
host would (its own data folder, the same database), the steps a worker runs first on it:

* a job: claim it; fetch its images from SQL (``ensure_inputs``); build its ``PipelineConfig``
  from the stored options; ``localize_scene``'s stamp and ingest (everything before SfM except
  opening the gallery). A refusal is stored as the job's error the way ``run_job`` stores it,
  and ``GET /jobs/{id}`` must then show it;
* an evaluation: ``plan_evaluation``, the very task a worker runs; then for the first planned
  scenes: claim, the scene's config, its images' ingest and the harness's per-scene record
  (``scene_record``) of a localization that ranked nothing, which reads the ground truth. A
  refusal is stored as the scene's error.

A worker step ends "ok", "refused" (one of the project's own errors, ``GeolocError``, whose
message is what gets stored) or "unhandled" (anything else: a bug). A planned evaluation counts
as unhandled when the dataset reader raised something else than ``DatasetError``/``OSError``,
the two ``plan_evaluation`` stores as they are (anything else is stored as a bare traceback line).
"""

from __future__ import annotations

import os
import shutil
import traceback
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from fastapi.testclient import TestClient
from fuzz_strategies import (
    Entry,
    EvaluationCase,
    FormCase,
    Member,
    OptionsCase,
    Raw,
    UploadCase,
    build_zip,
    encoded_image,
    to_json,
)
from httpx import Response

from service.api.deps import TaskQueue
from service.api.main import create_app
from service.config import Settings
from service.crud import evaluations as eval_crud
from service.crud import jobs as crud
from service.db import session_scope, upgrade_database
from service.jobs import TASK_LOCALIZE, TASK_PLAN_EVALUATION
from service.jobs import sync as job_io
from service.jobs.runner import (
    MAX_ATTEMPTS,
    STALE_AFTER,
    _reason,
    plan_evaluation,
    scene_options,
)
from worker.datasets import DatasetError, Scene, open_dataset
from worker.errors import GeolocError
from worker.evaluate import scene_record
from worker.images import image_files
from worker.ingest import IngestConfig, ingest_images
from worker.localize.reconstruction import stamp_of
from worker.pipeline import PipelineConfig
from worker.result import LocalizationResult
from worker.sfm import SfMConfig

ADMIN = "s3cret"
BOUNDARY = "geoloc-fuzz-0c1d7e9f2b"
# Small caps, so that bombs and oversize archives fit in a fast run.
UPLOAD_MAX_BYTES = 2 << 20
UPLOAD_MAX_UNZIPPED = 4 << 20
UPLOAD_MAX_MEMBERS = 40
UPLOAD_MAX_PIXELS = 1_000_000
SCENES_CHECKED = 2  # planned scenes whose first worker step is run, per evaluation

Verdict = Literal["ok", "refused", "unhandled"]


class StoredQueue(TaskQueue):
    """The queue boundary: a sent task is recorded, not delivered (nothing runs it)."""

    def __init__(self) -> None:
        super().__init__(app=None)  # type: ignore[arg-type]  # no Celery app: nothing leaves
        self.sent: list[tuple[str, tuple[Any, ...]]] = []

    def send(self, name: str, *args: Any) -> str:
        self.sent.append((name, args))
        return uuid.uuid4().hex

    def revoke(self, task_id: str) -> None:
        pass

    def ping_broker(self) -> None:
        pass

    def queue_depth(self) -> int:
        return len(self.sent)


@dataclass
class Outcome:
    category: str
    status: int
    worker: Verdict | None = None  # None: nothing was accepted, no worker step ran
    reason: str = ""  # of a refusal: the body's detail, or the worker step's stored error
    problems: list[str] = field(default_factory=list)  # broken properties, with the evidence

    @property
    def failed(self) -> bool:
        return self.status >= 500 or self.worker == "unhandled" or bool(self.problems)


def multipart(parts: list[tuple[str, str | None, bytes]]) -> tuple[bytes, str]:
    """(body, content type) of a form with these (field, filename, data) parts."""
    out = b""
    for name, filename, data in parts:
        disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename is not None
                                              else "")
        out += (f"--{BOUNDARY}\r\nContent-Disposition: {disp}\r\n\r\n".encode("utf-8", "replace")
                + data + b"\r\n")
    return out + f"--{BOUNDARY}--\r\n".encode(), f"multipart/form-data; boundary={BOUNDARY}"


GOOD_ZIP = build_zip([Member(f"views/{i}.jpg", encoded_image(".jpg", 24, 24, 3, i))
                      for i in range(3)])


def materialize(entries: tuple[Entry, ...], folder: Path) -> None:
    """Write a case's dataset tree under ``folder``; an entry that cannot exist (its parent is a
    file, a name too long for the file system) is left out, as it could not be on disk."""
    folder.mkdir(parents=True)
    base = os.fsencode(folder)
    for e in entries:
        path = os.path.join(base, *(p if isinstance(p, bytes) else os.fsencode(p)
                                    for p in e.parts))
        try:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            if os.path.lexists(path):
                continue
            if e.kind == "dir":
                os.mkdir(path)
            elif e.kind == "symlink":
                os.symlink(e.target, path)
            else:
                with open(path, "wb") as f:
                    f.write(e.data)
        except OSError:
            continue


def describe(case: Any) -> str:
    """The case, shortened for a report: an evaluation's body before its folder."""
    if isinstance(case, EvaluationCase):
        text = (f"EvaluationCase(body={case.body!r}, auth={case.auth!r}, layout={case.layout!r}, "
                f"entries={case.entries!r})")
    else:
        text = repr(case)
    return "case: " + (text if len(text) <= 1500 else text[:1500] + "...")


class ErrorLog:
    """Around the app: keeps the traceback of an exception that became a 500 (the evidence)."""

    def __init__(self, app: Any) -> None:
        self.app, self.last = app, ""

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        try:
            await self.app(scope, receive, send)
        except Exception:
            self.last = traceback.format_exc()
            raise


class Harness:
    """The app, its database (SQLite under ``root`` unless given) and a worker's data folder
    under ``root``; use as a context."""

    def __init__(self, root: Path, database_url: str | None = None) -> None:
        self.root = root
        url = database_url or f"sqlite:///{root / 'geoloc.sqlite3'}"
        common: dict[str, Any] = dict(
            database_url=url, admin_token=ADMIN, datasets_dir=root / "datasets",
            environment="development", require_api_keys=False, device="cpu",
            upload_max_bytes=UPLOAD_MAX_BYTES, upload_max_unzipped_bytes=UPLOAD_MAX_UNZIPPED,
            upload_max_members=UPLOAD_MAX_MEMBERS, upload_max_image_pixels=UPLOAD_MAX_PIXELS)
        self.settings = Settings(data_dir=root / "api", **common)
        self.worker = Settings(data_dir=root / "worker", **common)  # another host's folder
        self.settings.datasets_dir.mkdir(parents=True, exist_ok=True)  # type: ignore[union-attr]
        upgrade_database(url)
        self.url = url
        self.queue = StoredQueue()
        self.errors = ErrorLog(create_app(self.settings, self.queue))
        self.client = TestClient(self.errors, raise_server_exceptions=False)
        self._n = 0

    def __enter__(self) -> Harness:
        self.client.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.client.__exit__(*exc)

    # --- one case ---------------------------------------------------------------------------

    def run(self, category: str, case: Any) -> Outcome:
        out = self._run(category, case)
        if out.failed:
            out.problems.insert(0, describe(case))
        return out

    def _run(self, category: str, case: Any) -> Outcome:
        if isinstance(case, UploadCase):
            parts = [("file", case.filename, case.zip_bytes)]
            if case.options is not None:
                parts.append(("options", None, case.options.encode("utf-8", "surrogatepass")))
            return self._job(category, *multipart(parts))
        if isinstance(case, OptionsCase):
            parts = [("file", "scene.zip", GOOD_ZIP)]
            if case.as_bytes is not None:
                parts.append(("options", None, case.as_bytes))
            elif case.options is not None:
                parts.append(("options", None, case.options.encode("utf-8", "surrogatepass")))
            return self._job(category, *multipart(parts))
        if isinstance(case, FormCase):
            return self._job(category, case.body, case.content_type)
        if isinstance(case, EvaluationCase):
            return self._evaluation(category, case)
        raise TypeError(f"not a fuzz case: {case!r}")

    def _answer(self, category: str, r: Response, accepted: tuple[int, ...]) -> Outcome:
        """The answer's properties: an expected 2xx, or a 4xx whose body says why."""
        out = Outcome(category, r.status_code)
        if r.status_code >= 500:
            out.problems.append(f"{r.status_code} {r.text[:300]}\n{self.errors.last[-1500:]}")
            return out
        if r.status_code in accepted:
            return out
        try:
            detail = r.json().get("detail")
        except (ValueError, AttributeError):
            detail = None
        out.reason = f"{r.status_code} " + (
            detail if isinstance(detail, str) else str((detail or [{}])[0].get("msg", detail)))
        if r.status_code < 400:
            out.problems.append(f"status {r.status_code}: {r.text[:500]}")
        elif not detail or (isinstance(detail, str) and not detail.strip()):
            out.problems.append(f"{r.status_code} without a reason: {r.text[:300]}")
        return out

    # --- jobs -----------------------------------------------------------------------------

    def _job(self, category: str, body: bytes, content_type: str) -> Outcome:
        sent = len(self.queue.sent)
        r = self.client.post("/jobs", content=body,
                             headers={"content-type": content_type.encode("utf-8", "replace")})
        out = self._answer(category, r, (202,))
        if r.status_code == 202:
            job_id = r.json()["id"]
            if self.queue.sent[sent:] != [(TASK_LOCALIZE, (job_id,))]:
                out.problems.append(f"accepted job {job_id} was not queued once")
            out.worker = self._work_job(job_id, out)
            gone = self.client.delete(f"/jobs/{job_id}")
            if gone.status_code != 204:
                out.problems.append(f"DELETE /jobs/{job_id}: {gone.status_code} {gone.text[:200]}")
        elif len(self.queue.sent) != sent:
            out.problems.append("a refused job was queued")
        jobs_dir = self.settings.jobs_dir
        if jobs_dir.exists() and any(jobs_dir.iterdir()):
            out.problems.append(f"files left in the jobs folder: {sorted(jobs_dir.iterdir())[:3]}")
            shutil.rmtree(jobs_dir)
        return out

    def _work_job(self, job_id: str, out: Outcome) -> Verdict:
        ws = self.worker
        with session_scope(self.url) as s:
            claim = crud.claim_job(session=s, job_id=job_id, worker="fuzz", stale_after=STALE_AFTER,
                                   max_attempts=MAX_ATTEMPTS)
        if claim is None:
            out.problems.append(f"queued job {job_id} could not be claimed")
            return "unhandled"
        verdict: Verdict = "ok"
        error = None
        try:
            images = job_io.ensure_inputs(ws, job_id)
            cfg = PipelineConfig.from_options(claim.options)
            stamp_of(images, cfg, SfMConfig())
            ingest_images(images, ws.jobs_dir / job_id / "recon",
                          IngestConfig(n_views=cfg.views, max_size=cfg.work_size))
        except GeolocError as exc:
            verdict, error = "refused", _reason(exc)
        except Exception as exc:
            verdict, error = "unhandled", _reason(exc)
            out.problems.append(f"job {job_id} options {claim.options}: {traceback.format_exc()}")
        finally:
            shutil.rmtree(ws.jobs_dir / job_id, ignore_errors=True)
        if error is not None:
            out.reason = "worker: " + error
            with session_scope(self.url) as s:
                crud.fail_job(session=s, claim=claim, error=error)
        r = self.client.get(f"/jobs/{job_id}")
        if r.status_code != 200:
            out.problems.append(f"GET /jobs/{job_id}: {r.status_code} {r.text[:300]}")
        elif error is not None and (r.json()["state"] != "failed" or r.json()["error"] != error):
            out.problems.append(f"stored reason not shown: {r.json()['state']} {r.json()['error']}")
        return verdict

    # --- evaluations ------------------------------------------------------------------------

    def _evaluation(self, category: str, case: EvaluationCase) -> Outcome:
        self._n += 1
        name = f"case{self._n:06d}"
        folder = self.settings.datasets_dir / name  # type: ignore[operator]
        materialize(case.entries, folder)
        try:
            return self._post_evaluation(category, case, name, folder)
        finally:
            shutil.rmtree(folder, ignore_errors=True)
            shutil.rmtree(self.worker.data_dir / "evaluations", ignore_errors=True)

    def _post_evaluation(self, category: str, case: EvaluationCase, name: str,
                         folder: Path) -> Outcome:
        def fill(v: Any) -> Any:
            if isinstance(v, str):
                return v.replace("{case}", name).replace("{abs}", str(folder))
            return {k: fill(x) for k, x in v.items()} if isinstance(v, dict) else v

        body = case.body if isinstance(case.body, Raw) else fill(case.body)
        headers = {"content-type": "application/json"}
        if case.auth is not None:
            headers["authorization"] = case.auth
        sent = len(self.queue.sent)
        r = self.client.post("/evaluations", headers=headers,
                             content=to_json(body).encode("utf-8", "surrogatepass"))
        out = self._answer(category, r, (200, 202))
        if r.status_code in (200, 202):
            ev_id = r.json()["id"]
            if self.queue.sent[sent:] != [(TASK_PLAN_EVALUATION, (ev_id,))]:
                out.problems.append(f"accepted evaluation {ev_id} was not queued once")
            out.worker = self._work_evaluation(ev_id, out)
        return out

    def _work_evaluation(self, ev_id: str, out: Outcome) -> Verdict:
        with session_scope(self.url) as s:
            ev = eval_crud.get_evaluation(session=s, evaluation_id=ev_id)
            assert ev is not None
            root, layout, options = Path(ev.dataset_path), ev.layout, dict(ev.options)
        verdict: Verdict = "ok"
        # What plan_evaluation's own try block sees: the dataset reader's error, if any.
        for height in options.get("heights") or ([None] if layout == "university1652" else [300]):
            try:
                open_dataset(root, layout, height)  # type: ignore[arg-type]
            except (DatasetError, OSError):
                verdict = "refused"
            except Exception:
                out.problems.append(f"open_dataset({root.name}, {layout}, {height}): "
                                    f"{traceback.format_exc()}")
                return "unhandled"
        try:
            todo = plan_evaluation(ev_id, self.worker)
        except Exception:
            out.problems.append(f"plan_evaluation raised: {traceback.format_exc()}")
            return "unhandled"
        public = self._read_evaluation(ev_id, out)
        if public is None:
            return "unhandled"
        if public["state"] == "failed":
            out.reason = f"worker: {public['error']}"
            if not (public["error"] or "").strip():
                out.problems.append("evaluation failed without a reason")
            return "refused"
        if public["scenes"] == 0:
            out.problems.append(f"evaluation {public['state']} with no scenes")
        for pk in todo[:SCENES_CHECKED]:
            scene = self._work_scene(pk, out)
            if scene == "unhandled" or (scene == "refused" and verdict == "ok"):
                verdict = scene
        self._read_evaluation(ev_id, out)
        return verdict

    def _read_evaluation(self, ev_id: str, out: Outcome) -> dict[str, Any] | None:
        r = self.client.get(f"/evaluations/{ev_id}", headers={"authorization": f"Bearer {ADMIN}"})
        if r.status_code != 200:
            out.problems.append(f"GET /evaluations/{ev_id}: {r.status_code} {r.text[:300]}")
            return None
        return r.json()

    def _work_scene(self, scene_pk: int, out: Outcome) -> Verdict:
        with session_scope(self.url) as s:
            claim = eval_crud.claim_scene(session=s, scene_pk=scene_pk, stale_after=STALE_AFTER)
        if claim is None:
            out.problems.append(f"planned scene {scene_pk} could not be claimed")
            return "unhandled"
        work = self.worker.data_dir / "evaluations" / claim.evaluation_id / claim.scene_id
        verdict: Verdict = "ok"
        error = None
        try:  # run_scene -> _evaluate -> localize_scene, up to SfM, then the scene's record
            cfg = PipelineConfig.from_options(scene_options(claim.options))
            images_dir = Path(claim.images_dir)
            scene = Scene(claim.scene_id, tuple(image_files(images_dir)), claim.true_tile_id,
                          claim.truth)
            work.mkdir(parents=True, exist_ok=True)
            stamp_of(images_dir, cfg, SfMConfig())
            ingest_images(images_dir, work / "recon",
                          IngestConfig(n_views=cfg.views, max_size=cfg.work_size))
            nothing = LocalizationResult(mode=cfg.mode, ranking=[], location=None, iterations=[])
            scene_record(scene, nothing, lambda _tile: None)
        except GeolocError as exc:
            verdict, error = "refused", _reason(exc)
        except Exception as exc:
            verdict, error = "unhandled", _reason(exc)
            out.problems.append(f"scene {claim.scene_id!r} ({claim.images_dir!r}, truth "
                                f"{claim.truth!r}): {traceback.format_exc()}")
        if error is not None:
            out.reason = out.reason or f"worker (scene): {error}"
            with session_scope(self.url) as s:
                eval_crud.fail_scene(session=s, claim=claim, error=error)
                eval_crud.maybe_finish_evaluation(session=s, evaluation_id=claim.evaluation_id)
        return verdict
