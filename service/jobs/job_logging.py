"""Every log line written while a task runs names its job (``[job <id>]``), in the worker's
own log and in what the API shows."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from typing import Any

from celery.signals import task_postrun, task_prerun

from service.jobs import TASK_SUBJECT

# One task at a time per worker process (concurrency 1, prefork), so a process-wide value
# covers the job's own threads (heartbeat) too.
_current: str | None = None


@contextlib.contextmanager
def job_logging(subject: str, ident: object) -> Iterator[None]:
    """Prefix every log line of this process with ``[<subject> <ident>]`` while it runs."""
    global _current
    previous, _current = _current, f"[{subject} {ident}]"
    try:
        yield
    finally:
        _current = previous


def install_job_log_context() -> None:
    """A log-record factory that adds ``job`` to every record and prefixes its message."""
    old = logging.getLogRecordFactory()
    if getattr(old, "_geoloc_job", False):
        return

    def factory(*args: Any, **kwargs: Any) -> logging.LogRecord:
        record = old(*args, **kwargs)
        record.job = _current or "-"
        if _current and isinstance(record.msg, str) and not record.msg.startswith(_current):
            record.msg = f"{_current} {record.msg}"
        return record

    factory._geoloc_job = True  # type: ignore[attr-defined]
    logging.setLogRecordFactory(factory)


_open_contexts: dict[str, contextlib.ExitStack] = {}


@task_prerun.connect
def _task_started(task_id: str | None = None, task: Any = None, args: Any = None,
                  **_: Any) -> None:
    subject = TASK_SUBJECT.get(getattr(task, "name", ""))
    if subject and args and task_id:
        stack = contextlib.ExitStack()
        stack.enter_context(job_logging(subject, args[0]))
        _open_contexts[task_id] = stack


@task_postrun.connect
def _task_finished(task_id: str | None = None, **_: Any) -> None:
    stack = _open_contexts.pop(task_id or "", None)
    if stack is not None:
        stack.close()
