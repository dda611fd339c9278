"""Lazy access to the numba kernels, with a threading layer that coexists with torch."""

from __future__ import annotations

import ctypes
import logging
import os
import warnings
from importlib import metadata
from pathlib import Path
from types import ModuleType

log = logging.getLogger(__name__)

_layer: str | None = None


def _tbb_library() -> Path | None:
    """The ``libtbb.so.12`` of the pip-installed ``tbb`` distribution, or None."""
    try:
        files = metadata.distribution("tbb").files or []
    except metadata.PackageNotFoundError:
        return None
    for f in files:
        if f.name == "libtbb.so.12":
            path = Path(str(f.locate()))
            return path if path.is_file() else None
    return None


def _preload_tbb() -> bool:
    """Load pip's TBB so numba's ``tbbpool`` finds it: the wheel puts it in ``<venv>/lib``,
    which the dynamic loader does not search (numba/numba#6108); a library already loaded
    satisfies the extension's ``libtbb.so.12`` by its soname."""
    path = _tbb_library()
    if path is None:
        return False
    try:
        ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
    except OSError as exc:
        log.info("cannot load %s (%s)", path, exc)
        return False
    return True


def threading_layer() -> str:
    """Pick numba's threading layer once, before its pool starts; returns its name.

    ``tbb`` where the pinned ``tbb`` wheel loads: thread- and fork-safe, and its workers wait
    briefly for work instead of sleeping. ``workqueue`` otherwise: its workers poll with
    ``usleep(1)``, which the kernel's timer slack makes ~50 us, so each of the trainer's small
    parallel kernels paid 0.2-0.3 ms to start (bench/README.md "numba's threading layer":
    a training step 33 -> 20 ms with TBB, the same model). Not OpenMP: measured on 2 cores, its
    spin-waiting against torch's own OpenMP runtime once made every torch op ~30x slower.
    ``NUMBA_THREADING_LAYER`` in the environment wins (numba starts that one, raising where
    it cannot). Call it before anything asks numba for
    its threads (``numba.get_num_threads`` starts the pool).
    """
    global _layer
    if _layer is None:
        import numba

        tbb = _preload_tbb()  # also for an environment that asks for tbb (or "safe")
        if "NUMBA_THREADING_LAYER" in os.environ:
            _layer = numba.config.THREADING_LAYER
        else:
            numba.config.THREADING_LAYER = "tbb" if tbb else "workqueue"
            try:
                with warnings.catch_warnings():  # numba warns as well as raising
                    warnings.simplefilter("ignore")
                    numba.get_num_threads()  # starts the pool, or raises where TBB cannot run
            except (ValueError, ImportError) as exc:
                if numba.config.THREADING_LAYER == "workqueue":
                    raise
                log.info("numba's TBB threading layer unavailable (%s); using workqueue", exc)
                numba.config.THREADING_LAYER = "workqueue"
                numba.get_num_threads()
            _layer = numba.config.THREADING_LAYER
    return _layer


def kernels() -> ModuleType:
    """Import ``_kernels`` (compiles nothing until a kernel is called) after picking the layer.
    The ``workqueue`` fallback must not be entered from two Python threads at once, which the
    trainer never does."""
    threading_layer()
    from worker.splat import _kernels

    return _kernels


def train_kernels() -> ModuleType:
    """The trainer's kernels (``_train_kernels``), with the same threading layer."""
    threading_layer()
    from worker.splat import _train_kernels

    return _train_kernels
