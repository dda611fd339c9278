"""Lazy access to the numba kernels, with a threading layer that coexists with torch."""

from __future__ import annotations

import os
from types import ModuleType

_configured = False


def kernels() -> ModuleType:
    """Import ``_kernels`` (compiles nothing until a kernel is called) after picking the layer.

    numba's OpenMP layer and torch's own OpenMP runtime spin-wait against each other: measured on
    2 cores, every torch op after a numba parallel call became ~30x slower. The ``workqueue``
    layer has no idle spinning. It must not be entered from two Python threads at once, which
    the trainer never does; ``NUMBA_THREADING_LAYER`` in the environment still takes precedence
    (e.g. ``tbb`` for multi-threaded callers, when installed).
    """
    global _configured
    if not _configured:
        import numba

        if "NUMBA_THREADING_LAYER" not in os.environ:
            numba.config.THREADING_LAYER = "workqueue"
        _configured = True
    from worker.splat import _kernels

    return _kernels


def train_kernels() -> ModuleType:
    """The trainer's kernels (``_train_kernels``), with the same threading layer."""
    kernels()
    from worker.splat import _train_kernels

    return _train_kernels
