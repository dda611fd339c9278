"""bench/gpu_check.py on a CPU-only machine: a clear "not run" exit, and its sections' logic.

The GPU comparisons themselves need CUDA and gsplat; here each section runs with CPU stand-ins
for the device under test (the pure-torch reference rasterizer against the compiled CPU
kernels, CPU against CPU), which checks the script's measuring and comparing code.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[1] / "bench" / "gpu_check.py"


def _module():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-CUDA exit")
def test_without_cuda_it_exits_2_with_the_reason_and_the_install_line() -> None:
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": ""}
    r = subprocess.run([sys.executable, str(SCRIPT)], capture_output=True, text=True, env=env,
                       timeout=120, cwd=SCRIPT.parents[1])  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert "NOT RUN - no CUDA device is available" in r.stderr
    assert "pip install -e '.[gpu]' (gsplat==1.5.3)" in r.stderr
    assert r.stdout == ""


def test_the_gsplat_pin_is_the_same_everywhere() -> None:
    from worker.splat._gsplat import GSPLAT_REQUIREMENT

    pyproject = (SCRIPT.parents[1] / "pyproject.toml").read_text()
    assert _module().GSPLAT_REQUIREMENT == GSPLAT_REQUIREMENT
    assert f'gpu = ["{GSPLAT_REQUIREMENT}"]' in pyproject


def test_sections_measure_and_compare_on_cpu_stand_ins(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))  # no developer's checkpoint
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hf"))
    gc = _module()
    rows = gc.raster_parity(ref=("cpu", "cpu"), test=("torch", "cpu"), n=150, size=(40, 30))
    assert [r["check"].split(":")[0] for r in rows] == ["raster pinhole", "raster ortho"]
    for r in rows:
        assert r["ok"], r
        assert r["image_max_abs"] < 1e-4 and r["grad_rel_l2[means]"] < 1e-3
        assert r["visible"][0] == r["visible"][1] > 0

    rows = gc.train_speed(devices=("cpu", "cpu"), views=3, size=32, iterations=15)
    assert [r["check"] for r in rows] == ["train cpu", "train cpu", "train cpu vs cpu"]
    assert rows[0]["steps_per_s"] > 0 and rows[0]["heldout_psnr_db"] > 5
    assert rows[2]["ok"] and rows[2]["psnr_drop_db"] == pytest.approx(0.0, abs=1e-9)

    rows = gc.dinov2_throughput(arch="vits14", devices=("cpu",), images=3, cpu_images=3,
                                batch=2, image_size=28, weights_dir=tmp_path)  # fmt: skip
    assert rows[0]["images"] == 3 and rows[0]["images_per_s"] > 0
    assert rows[0]["weights"].startswith("RANDOM weights")
