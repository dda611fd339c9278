"""The compiled projection, its backward and the tile binning (worker/splat/_project.cpp)
against the numba kernels they replace: the same screen-space Gaussians, tile pairs and
gradients on scenes with culled Gaussians (behind the camera, outside the view, a zero
quaternion), clamped pinhole Jacobians, counts that leave a partial group of four, both camera
models; their input checks; and the backend's fallback to numba where the module is missing."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch

from tests.splat.conftest import random_scene
from worker.splat import _cpu, rasterize


@pytest.fixture(scope="module")
def compiled():
    mod = _cpu.compiled_projection()
    if mod is None:
        # CI builds the extension with `make install`: missing there is a failure, not a skip.
        why = _cpu.compiled_projection_unavailable()
        if os.environ.get("CI"):
            pytest.fail(f"compiled projection kernels unavailable: {why}")
        pytest.skip(f"compiled projection kernels unavailable: {why}")
    return mod


W, H = 70, 50  # partial edge tiles


def _scene(n, seed):
    """random_scene with every culling case mixed in, as float32 numpy arrays."""
    means, quats, scales, _, _ = (p.numpy().copy() for p in random_scene(n, seed))
    rng = np.random.default_rng(seed)
    k = n // 10
    means[:k, 2] = rng.uniform(-1.0, 0.005, k)  # behind the camera or inside the near plane
    means[k:2 * k, 0] = rng.uniform(6.0, 12.0, k)  # far outside the view: culled, or clamped
    quats[2 * k:2 * k + 3] = 0.0  # a zero quaternion is culled
    scales[3 * k:4 * k] *= 20.0  # large footprints, many tiles
    return means, quats, scales


def _camera(model):
    c, s = math.cos(0.3), math.sin(0.3)
    vm = np.array([[c, 0, s, 0.1], [0, 1, 0, -0.2], [-s, 0, c, 0.5], [0, 0, 0, 1]], np.float32)
    f = 60.0 if model == "pinhole" else W / 2.4
    return vm, (f, f * 1.1, W / 2 - 3.0, H / 2 + 2.0)


def _project(impl, compiled, means, quats, scales, vm, cam, model, threads=2):
    n = means.shape[0]
    out = (np.zeros((n, 2), np.float32), np.zeros((n, 3), np.float32), np.zeros(n, np.float32),
           np.zeros(n, np.int32), np.zeros((n, 4), np.int32))
    args = (means, quats, scales, vm, *cam, W, H, 0.01, model == "ortho", *out)
    if impl == "numba":
        _cpu._kernels().project_fwd(*args)
    else:
        compiled.project_fwd(*args, threads)
    return out


def _grads(impl, compiled, means, quats, scales, vm, cam, model, radii, seed, threads=2):
    n = means.shape[0]
    rng = np.random.default_rng(seed)
    g2 = rng.standard_normal((n, 2)).astype(np.float32)
    gc = rng.standard_normal((n, 3)).astype(np.float32)
    out = (np.full((n, 3), 7.0, np.float32), np.full((n, 4), 7.0, np.float32),
           np.full((n, 3), 7.0, np.float32))  # overwritten everywhere, culled rows with 0
    args = (means, quats, scales, vm, *cam, W, H, model == "ortho", radii, g2, gc, *out)
    if impl == "numba":
        _cpu._kernels().project_bwd(*args)
    else:
        compiled.project_bwd(*args, threads)
    return out


def _close(got, want, rtol=1e-5):
    scale = max(1.0, float(np.abs(want).max()))
    np.testing.assert_allclose(got, want, rtol=rtol, atol=rtol * scale)


@pytest.mark.parametrize("model", ["pinhole", "ortho"])
@pytest.mark.parametrize("n", [1, 7, 1003])
def test_projection_matches_numba(compiled, model, n):
    means, quats, scales = _scene(n, seed=n)
    vm, cam = _camera(model)
    want = _project("numba", compiled, means, quats, scales, vm, cam, model)
    got = _project("compiled", compiled, means, quats, scales, vm, cam, model)
    m2, cn, dep, rad, rects = got
    np.testing.assert_array_equal(rad, want[3])
    np.testing.assert_array_equal(rects, want[4])
    _close(dep, want[2], rtol=1e-6)  # numba contracts to FMA here: float rounding apart
    _close(m2, want[0])
    _close(cn, want[1])
    assert (rad[quats.any(axis=1) == 0] == 0).all()
    if n > 100:  # every case occurs: culled, visible, wider than one tile
        assert (rad == 0).sum() > n // 10 and (rad > 0).sum() > n // 2
        assert ((rects[:, 2] - rects[:, 0]) > 2).any()


@pytest.mark.parametrize("model", ["pinhole", "ortho"])
def test_projection_backward_matches_numba(compiled, model):
    means, quats, scales = _scene(1003, seed=3)
    vm, cam = _camera(model)
    radii = _project("numba", compiled, means, quats, scales, vm, cam, model)[3]
    # Culled rows break the runs of four the SIMD lanes take: every phase of a run occurs.
    assert (radii == 0).any() and (radii > 0).any()
    want = _grads("numba", compiled, means, quats, scales, vm, cam, model, radii, 5)
    got = _grads("compiled", compiled, means, quats, scales, vm, cam, model, radii, 5)
    for g, w in zip(got, want, strict=True):
        _close(g, w)
        assert (g[radii == 0] == 0).all()
    for threads in (1, 3):  # the work split does not change a value
        again = _grads("compiled", compiled, means, quats, scales, vm, cam, model, radii, 5,
                       threads)  # fmt: skip
        for g, a in zip(got, again, strict=True):
            np.testing.assert_array_equal(a, g)


@pytest.mark.parametrize("model", ["pinhole", "ortho"])
def test_binning_matches_numba(compiled, model):
    means, quats, scales = _scene(1003, seed=11)
    vm, cam = _camera(model)
    _, _, dep, rad, rects = _project("numba", compiled, means, quats, scales, vm, cam, model)
    tx, ty = (W + 15) // 16, (H + 15) // 16
    want_off, want_ids = _cpu._kernels().bin_tiles(rects, dep, rad, tx * ty, tx)
    offsets = np.full(tx * ty + 1, -1, np.int64)
    ids = np.frombuffer(compiled.bin_tiles(rects, dep, rad, tx, ty, offsets), np.int32)
    np.testing.assert_array_equal(offsets, want_off)
    np.testing.assert_array_equal(ids, want_ids)
    assert ids.shape[0] > 1003


def test_kernel_input_checks(compiled):
    means, quats, scales = _scene(20, seed=1)
    vm, cam = _camera("pinhole")
    n = means.shape[0]
    out = [np.zeros((n, 2), np.float32), np.zeros((n, 3), np.float32), np.zeros(n, np.float32),
           np.zeros(n, np.int32), np.zeros((n, 4), np.int32)]

    def fwd(**kw):
        a = {"means": means, "quats": quats, "vm": vm, "width": W, **kw}
        compiled.project_fwd(a["means"], a["quats"], scales, a["vm"], *cam, a["width"], H, 0.01,
                             False, *out, 2)  # fmt: skip

    with pytest.raises(ValueError, match="quats"):
        fwd(quats=quats[:-1])
    with pytest.raises(ValueError, match="multiple of 3"):
        fwd(means=means.reshape(-1)[:-1])
    with pytest.raises(TypeError, match="means"):
        fwd(means=means.astype(np.float64))
    with pytest.raises(ValueError, match="viewmat"):
        fwd(vm=vm[:3])
    with pytest.raises(ValueError, match="positive"):
        fwd(width=0)
    fwd()
    rects, dep, rad = out[4], out[2], out[3]
    offsets = np.zeros(5, np.int64)
    with pytest.raises(ValueError, match="tile grid"):
        compiled.bin_tiles(rects, dep, rad, 1, 1, np.zeros(2, np.int64))
    with pytest.raises(ValueError, match="offsets"):
        compiled.bin_tiles(rects, dep, rad, 5, 4, offsets)
    assert compiled.constants() == {"TILE": 16, "EPS2D": 0.3, "FOV_CLAMP": 0.3}


def test_backend_falls_back_to_numba_without_the_module(monkeypatch, camera):
    params = [p.requires_grad_(True) for p in random_scene(300, 5)]
    args = (camera["viewmat"], camera["K_pinhole"], camera["width"], camera["height"])

    def run():
        for p in params:
            p.grad = None
        img, alpha, _ = rasterize(*params, *args, backend="cpu")
        (img.sum() + alpha.sum()).backward()
        return img.detach(), [p.grad.clone() for p in params]

    want = run()
    monkeypatch.setattr(_cpu, "_projection_mod", None)
    monkeypatch.setattr(_cpu, "_projection_error", "not built (no compiler)")
    monkeypatch.setattr(_cpu, "COMPOSITING", "compiled")
    with pytest.raises(RuntimeError, match="no compiler"):
        run()
    monkeypatch.setattr(_cpu, "COMPOSITING", "auto")
    got = run()
    torch.testing.assert_close(got[0], want[0], atol=2e-5, rtol=1e-4)
    for g, w in zip(got[1], want[1], strict=True):
        torch.testing.assert_close(g, w, atol=1e-4, rtol=1e-3)
