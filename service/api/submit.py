"""Receiving a job and queueing it.

:func:`read_job_form` parses the ``multipart/form-data`` body of ``POST /jobs`` as it arrives
and writes the file part straight into the job's folder (no spool to the system's temp dir);
:func:`submit_job` creates the job row and enqueues it as one step: both happen or neither is
left.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fastapi import HTTPException, Request
from python_multipart.multipart import MultipartParseError, MultipartParser, parse_options_header
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from service.api.deps import TaskQueue
from service.config import Settings
from service.crud import jobs as crud
from service.crud.transfer import store_inputs
from service.jobs.celery_app import TASK_FOR_KIND
from service.uploads import UploadError, ZipSink, too_large

MAX_OPTIONS_BYTES = 64 << 10
MAX_OPTIONS_DEPTH = 20
FORM_FIELDS = ("file", "options")


@dataclass
class JobForm:
    sink: ZipSink | None
    options: str | None


async def read_job_form(request: Request, job_dir: Path, max_bytes: int) -> JobForm:
    """Stream the form: the ``file`` part into ``job_dir/upload.zip`` (capped at ``max_bytes``),
    the ``options`` part into memory (capped). On any error ``job_dir`` is gone again."""
    ctype, params = parse_options_header(request.headers.get("content-type"))
    boundary = params.get(b"boundary")
    if ctype != b"multipart/form-data" or not boundary:
        raise HTTPException(422, "send the zip as multipart/form-data field 'file'")
    form = JobForm(sink=None, options=None)
    state: dict[str, Any] = {"field": b"", "value": b"", "headers": {}, "name": None}
    options = bytearray()
    pending: list[bytes] = []

    def on_header_field(data: bytes, start: int, end: int) -> None:
        state["field"] += data[start:end]

    def on_header_value(data: bytes, start: int, end: int) -> None:
        state["value"] += data[start:end]

    def on_header_end() -> None:
        state["headers"][state["field"].lower()] = state["value"]
        state["field"] = state["value"] = b""

    def on_headers_finished() -> None:
        _, disp = parse_options_header(state["headers"].get(b"content-disposition"))
        name = disp.get(b"name", b"").decode("utf-8", "replace")
        state["headers"] = {}
        if name not in FORM_FIELDS:
            raise HTTPException(422, f"unexpected form field {name!r}; expected one of "
                                     f"{', '.join(FORM_FIELDS)}")
        if (name == "file" and form.sink is not None) or (
                name == "options" and form.options is not None):
            raise HTTPException(422, f"form field {name!r} sent twice")
        state["name"] = name
        if name == "file":
            form.sink = ZipSink(job_dir, max_bytes)
        else:
            form.options = ""

    def on_part_data(data: bytes, start: int, end: int) -> None:
        if state["name"] == "file":
            pending.append(bytes(data[start:end]))
        else:
            options.extend(data[start:end])
            if len(options) > MAX_OPTIONS_BYTES:
                raise HTTPException(413, too_large(MAX_OPTIONS_BYTES, "options field").message)

    parser = MultipartParser(boundary, {
        "on_header_field": on_header_field, "on_header_value": on_header_value,
        "on_header_end": on_header_end, "on_headers_finished": on_headers_finished,
        "on_part_data": on_part_data,
    })

    def write_pending() -> None:
        assert form.sink is not None
        for piece in pending:
            form.sink.write(piece)

    try:
        async for chunk in request.stream():
            parser.write(chunk)
            if pending:
                await run_in_threadpool(write_pending)
                pending.clear()
        parser.finalize()
    except UploadError as exc:
        _discard(form)
        raise HTTPException(exc.status, exc.message) from exc
    except MultipartParseError as exc:
        _discard(form)
        raise HTTPException(422, f"malformed multipart body: {exc}") from exc
    except BaseException:
        _discard(form)
        raise
    if form.options is not None:
        form.options = options.decode("utf-8", "replace")
    if form.sink is None:
        raise HTTPException(422, "missing form field 'file' (a zip of drone images)")
    form.sink.close()
    return form


def _discard(form: JobForm) -> None:
    if form.sink is not None:
        form.sink.discard()


def _reject_constant(name: str) -> None:
    raise ValueError(f"{name} is not standard JSON")


def _depth(raw: str) -> int:
    """Deepest nesting of brackets outside strings (checked before json.loads recurses)."""
    depth = deepest = 0
    in_string = escaped = False
    for ch in raw:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest


def parse_options_json(raw: str | None) -> Any:
    """The options field as JSON: standard JSON only (no NaN/Infinity), nested at most
    MAX_OPTIONS_DEPTH deep. ValueError says why not."""
    if not raw:
        return {}
    if (d := _depth(raw)) > MAX_OPTIONS_DEPTH:
        raise ValueError(f"JSON nested {d} deep, more than {MAX_OPTIONS_DEPTH}")
    return json.loads(raw, parse_constant=_reject_constant)


def submit_job(
    *, session: Session, queue: TaskQueue, settings: Settings, job_id: str, kind: str,
    options: dict[str, Any], images: list[str] | None = None, ignored: list[str] | None = None,
    client_id: int | None = None,
) -> None:
    """Create the job (with its images, read from ``jobs_dir/<id>/images``, stored in SQL for
    workers on other hosts) and queue it."""
    try:
        crud.create_job(session=session, job_id=job_id, kind=kind, options=options,
                        images=images, ignored=ignored, client_id=client_id)
        if images:
            store_inputs(session=session, job_id=job_id,
                         images_dir=settings.jobs_dir / job_id / "images", names=images)
        session.commit()  # the row must exist before a worker can receive the task
        task_id = queue.send(TASK_FOR_KIND[kind], job_id)
    except Exception as exc:
        session.rollback()
        discard_job(session=session, settings=settings, job_id=job_id)
        raise HTTPException(503, f"could not queue the job: {type(exc).__name__}: {exc}") from exc
    crud.set_task_id(session=session, job_id=job_id, task_id=task_id)
    session.commit()


def discard_job(*, session: Session, settings: Settings, job_id: str) -> None:
    crud.delete_job(session=session, job_id=job_id)
    session.commit()
    crud.remove_job_files(jobs_dir=settings.jobs_dir, job_id=job_id)
