"""Stopping a child process that was started in its own session (``start_new_session=True``),
as the demo starts the API and the worker (and the benches and tests do the same).

Not a command itself (no ``command`` attribute): ``service.cli`` skips it when registering.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess


def stop_group(p: subprocess.Popen[bytes] | subprocess.Popen[str], grace_s: float = 15.0) -> None:
    """SIGTERM to ``p`` itself, up to ``grace_s`` seconds for it to exit, then SIGKILL to its
    whole process group (what it left behind, or all of it when it did not exit); ``p`` is
    reaped either way. Nothing is sent to a process that has exited already.

    ``p`` alone gets the SIGTERM, as ``docker stop`` signals only a container's first process:
    sent to the group, it also kills a Celery worker's pool child, which the pool replaces while
    shutting down and then waits on forever (billiard: the new child holds the task queue's
    lock), so a worker that had run a job never exited before the SIGKILL.
    """
    if p.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        p.send_signal(signal.SIGTERM)
    with contextlib.suppress(subprocess.TimeoutExpired):
        p.wait(timeout=grace_s)
    # The group outlives its leader while members remain, so its id cannot have been reused.
    with contextlib.suppress(ProcessLookupError):
        os.killpg(p.pid, signal.SIGKILL)
    p.wait(timeout=5)
