"""The cores of a host shared among the worker processes on it: the thread pools of every
library a job uses are sized before they start (set in the worker's main process, applied again
in each forked job process)."""

from __future__ import annotations

import os
from typing import Any

from celery.signals import worker_process_init

# Read when each library starts its pool; set before any of them is imported in a job process.
THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")


def threads_per_worker(workers_on_host: int, cores: int | None = None) -> int:
    """Threads each of ``workers_on_host`` worker processes may use: cores // workers, >= 1.
    Two workers on 2 cores with 2 threads each would oversubscribe the machine (bench/
    evaluate_throughput.py measures it)."""
    if workers_on_host < 1:
        raise ValueError(f"workers_on_host must be >= 1, got {workers_on_host}")
    return max(1, (cores or os.cpu_count() or 1) // workers_on_host)


def set_worker_threads(threads: int) -> None:
    """Give the job processes this worker forks ``threads`` threads each: the environment their
    thread pools read on start (numba, OpenMP: pycolmap, torch), and torch and OpenCV set again
    once each job process starts (worker_process_init). Call it before those are imported."""
    for var in THREAD_ENV:
        os.environ[var] = str(threads)
    os.environ["GEOLOC_WORKER_THREADS"] = str(threads)


def worker_threads() -> int | None:
    """This worker process's share of the cores (``set_worker_threads``), None outside one."""
    raw = os.environ.get("GEOLOC_WORKER_THREADS")
    return int(raw) if raw else None


@worker_process_init.connect
def _apply_threads(**_: Any) -> None:
    threads = worker_threads()
    if threads is None:
        return
    import cv2
    import torch

    # numba takes NUMBA_NUM_THREADS from the environment; numba.set_num_threads here would
    # start its threading layer before worker.splat._jit picks the one that coexists with torch.
    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)


