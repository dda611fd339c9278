"""numba's threading layer (worker/splat/_jit.py): TBB from the pinned wheel where it loads,
workqueue where it does not, the environment's choice above both; each in a fresh process,
since numba picks its layer once per process."""

from __future__ import annotations

import os
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

# Asks for the layer the way the rasterizer does (its thread count first), then runs a
# parallel kernel and prints what numba itself reports it ran on.
PROBE = """
{patch}
import numpy as np
from worker.splat import _cpu
from worker.splat._jit import threading_layer, train_kernels
_cpu._threads()
img = np.random.default_rng(0).random((16, 16, 3), dtype=np.float32)
out = np.empty((9, 16, 16), np.float32)
train_kernels().ssim_inputs(img, img, out)
import numba
print(threading_layer(), numba.threading_layer())
"""

NO_TBB = "import worker.splat._jit as j; j._tbb_library = lambda: None"


def _layers(patch: str = "", **env: str) -> list[str]:
    environ = {k: v for k, v in os.environ.items() if k != "NUMBA_THREADING_LAYER"}
    out = subprocess.run([sys.executable, "-c", PROBE.format(patch=patch)], cwd=ROOT,
                         env={**environ, **env}, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return out.stdout.split()


def _tbb_installed() -> bool:
    try:
        metadata.distribution("tbb")
    except metadata.PackageNotFoundError:
        return False
    return True


@pytest.mark.skipif(not _tbb_installed(), reason="the tbb wheel is not installed here")
def test_tbb_is_picked_where_its_wheel_is_installed() -> None:
    assert _layers() == ["tbb", "tbb"]


def test_workqueue_where_tbb_cannot_be_found() -> None:
    assert _layers(NO_TBB) == ["workqueue", "workqueue"]


def test_the_environment_wins() -> None:
    assert _layers(NUMBA_THREADING_LAYER="workqueue") == ["workqueue", "workqueue"]


@pytest.mark.skipif(not _tbb_installed(), reason="the tbb wheel is not installed here")
def test_the_layer_changes_the_speed_not_the_model(tmp_path: Path) -> None:
    """The same training (every step's parallel kernels: Adam, SH, SSIM, blur) under TBB and
    under workqueue gives the same model to the byte."""
    environ = {k: v for k, v in os.environ.items() if k != "NUMBA_THREADING_LAYER"}
    models = []
    for layer in ("tbb", "workqueue"):
        path = tmp_path / f"{layer}.ply"
        out = subprocess.run(
            [sys.executable, "bench/train.py", "--iterations", "60", "--size", "64", "--views",
             "6", "--save", str(path)],
            cwd=ROOT, env={**environ, "NUMBA_THREADING_LAYER": layer}, capture_output=True,
            text=True, timeout=600)
        assert out.returncode == 0, out.stderr
        models.append(path.read_bytes())
    assert models[0] == models[1]


def test_workqueue_where_numba_cannot_start_tbb() -> None:
    """TBB asked for but not loaded (as where its library is missing or too old): numba's
    launch fails and the layer falls back instead of every parallel kernel raising."""
    import ctypes.util

    got = _layers("import worker.splat._jit as j; j._preload_tbb = lambda: True")
    assert got[0] == got[1]  # the layer reported is the one numba ran on
    if ctypes.util.find_library("tbb") is None:  # the loader alone cannot find TBB here
        assert got == ["workqueue", "workqueue"]
