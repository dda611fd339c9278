"""Worker processes share a host's cores: threads per job process = cores // workers."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from service.jobs.threads import threads_per_worker


def test_threads_per_worker_divides_the_cores() -> None:
    assert threads_per_worker(1, cores=2) == 2
    assert threads_per_worker(2, cores=2) == 1
    assert threads_per_worker(3, cores=2) == 1  # never 0
    assert threads_per_worker(2, cores=16) == 8
    with pytest.raises(ValueError, match="workers_on_host"):
        threads_per_worker(0, cores=2)


def test_a_job_process_gets_the_thread_counts() -> None:
    """What `geoloc worker --workers-on-host N` sets up, then what Celery's job process runs
    on start (worker_process_init), seen by torch, numba and OpenCV in a fresh process."""
    code = (
        "from service.jobs.threads import set_worker_threads, _apply_threads\n"
        "set_worker_threads(1)\n"
        "import cv2, numba, torch, json\n"
        "_apply_threads()\n"
        "from service.jobs.threads import worker_threads\n"
        "print(json.dumps([torch.get_num_threads(), numba.get_num_threads(),"
        " cv2.getNumThreads(), worker_threads()]))\n"
    )
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    env.pop("GEOLOC_WORKER_THREADS", None)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True, timeout=120)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == [1, 1, 1, 1]  # last: SfM's


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux-only")
def test_idle_priority_reaches_threads_started_after_it() -> None:
    """`geoloc worker --idle --nice 5`: the process and a thread it starts afterwards (numba's,
    torch's, the pool's) run in the idle class, niced; in a fresh process, not this one."""
    code = (
        "import os, threading, json\n"
        "from service.commands.worker import lower_priority\n"
        "lower_priority(5, True)\n"
        "seen = []\n"
        "t = threading.Thread(target=lambda: seen.append(os.sched_getscheduler(0)))\n"
        "t.start(); t.join()\n"
        "print(json.dumps([os.sched_getscheduler(0), seen[0], os.nice(0)]))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60)
    base = os.nice(0)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == [os.SCHED_IDLE, os.SCHED_IDLE,
                                                               min(19, base + 5)]
