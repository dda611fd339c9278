"""Stopping a child process that was started in its own session (``start_new_session=True``),
as the demo starts the API and the worker (and the benches and tests do the same).

Not a command itself (no ``command`` attribute): ``service.cli`` skips it when registering.
"""

from __future__ import annotations

import os
import signal
import subprocess


def stop_group(p: subprocess.Popen[bytes] | subprocess.Popen[str], grace_s: float = 15.0) -> None:
    """SIGTERM to the process group of ``p``, up to ``grace_s`` seconds for it to exit, then
    SIGKILL; ``p`` is reaped either way. Nothing is sent to a process that has exited already."""
    if p.poll() is not None:
        return
    try:
        os.killpg(p.pid, signal.SIGTERM)
        try:
            p.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=5)
    except ProcessLookupError:  # the group ended between the poll and the signal
        p.wait(timeout=5)
