"""The compiled backend against the float64 pure-torch reference: values and every gradient."""

from __future__ import annotations

import pytest
import torch

from tests.splat.conftest import random_scene
from worker.splat import _cpu, rasterize

NAMES = ("means", "quats", "scales", "opacities", "colors")


def _run(params, vm, K, w, h, model, backend, dtype, bg=None):
    leaves = [p.detach().to(dtype).requires_grad_(True) for p in params]
    img, alpha, info = rasterize(
        *leaves, vm.to(dtype), K.to(dtype), w, h, camera_model=model, background=bg,
        backend=backend,
    )  # fmt: skip
    gen = torch.Generator().manual_seed(123)
    w_img = torch.randn(img.shape, generator=gen, dtype=torch.float64).to(dtype)
    w_a = torch.randn(alpha.shape, generator=gen, dtype=torch.float64).to(dtype)
    ((img * w_img).sum() + (alpha * w_a).sum()).backward()
    return img, alpha, info, [p.grad for p in leaves]


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b).norm() / b.norm().clamp_min(1e-30))


@pytest.fixture(params=["numba", "avx2", "avx512"])
def compositing(request, monkeypatch):
    """Every compositing kernel of the CPU backend (the compiled ones where built and where
    this CPU runs their instruction set)."""
    if request.param != "numba":
        mod = _cpu.compiled_compositing()
        if mod is None:
            pytest.skip(f"compiled compositing unavailable: {_cpu.compiled_unavailable()}")
        if request.param not in mod.isas():
            pytest.skip(f"this CPU cannot run {request.param}")
    monkeypatch.setattr(_cpu, "COMPOSITING", request.param)
    return request.param


@pytest.mark.parametrize("model", ["pinhole", "ortho"])
@pytest.mark.parametrize(
    ("seed", "opacity_lo", "channels"),
    [(0, 0.05, 3), (1, 0.9, 3), (2, 0.05, 1), (3, 0.3, 5)],
    ids=["translucent", "opaque", "gray", "5-channel"],
)
def test_cpu_matches_float64_reference(camera, compositing, model, seed, opacity_lo, channels):
    # "opaque": dense, nearly opaque layers exercise alpha clamping and early termination.
    n = 400 if opacity_lo > 0.5 else 250
    size = 3.0 if opacity_lo > 0.5 else 1.0
    params = list(random_scene(n, seed, opacity_lo=opacity_lo, size=size))
    params[4] = torch.rand(n, channels, generator=torch.Generator().manual_seed(seed))
    K = camera[f"K_{model}"]
    args = (camera["viewmat"], K, camera["width"], camera["height"], model)
    img, alpha, info, grads = _run(params, *args, "cpu", torch.float32)
    img_r, alpha_r, info_r, grads_r = _run(params, *args, "torch", torch.float64)

    assert info["n_visible"] == info_r["n_visible"] > 0.5 * n
    assert info["n_isect"] == info_r["n_isect"]
    torch.testing.assert_close(img.double(), img_r, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(alpha.double(), alpha_r, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(info["means2d"].double(), info_r["means2d"], atol=1e-3, rtol=1e-5)
    torch.testing.assert_close(info["radii"], info_r["radii"])
    if opacity_lo > 0.5:  # many pixels saturated: early termination was exercised
        assert float((alpha.detach() > 0.999).float().mean()) > 0.2
    for name, g, gr in zip(NAMES, grads, grads_r, strict=False):
        assert float(gr.norm()) > 0, name
        assert _rel(g, gr) < 1e-3, f"{model} d{name}: rel err {_rel(g, gr):.2e}"


def test_background_and_dtype_roundtrip(camera):
    params = random_scene(100, 7)
    bg = torch.tensor([0.2, 0.4, 0.6])
    img, alpha, _, grads = _run(params, camera["viewmat"], camera["K_pinhole"], 70, 50,
                                "pinhole", "cpu", torch.float64, bg.double())  # fmt: skip
    img_r, alpha_r, _, grads_r = _run(params, camera["viewmat"], camera["K_pinhole"], 70, 50,
                                      "pinhole", "torch", torch.float64, bg.double())  # fmt: skip
    assert img.dtype == torch.float64 and grads[0].dtype == torch.float64
    torch.testing.assert_close(img, img_r, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(img, img.new_tensor(0) + img_r, atol=1e-5, rtol=0)
    # Uncovered pixels show exactly the background.
    empty = alpha[..., 0] == 0
    assert bool(empty.any())
    torch.testing.assert_close(img[empty], bg.double().expand(int(empty.sum()), 3))
    for g, gr in zip(grads, grads_r, strict=False):
        assert _rel(g, gr) < 1e-3


def test_screen_space_gradient_is_exposed(camera):
    params = [p.clone().requires_grad_(True) for p in random_scene(50, 3)]
    img, _, info = rasterize(*params, camera["viewmat"], camera["K_pinhole"], 70, 50)
    info["means2d"].retain_grad()
    img.sum().backward()
    g2 = info["means2d"].grad
    assert g2.shape == (50, 2)
    visible = info["radii"] > 0
    assert float(g2[visible].abs().sum()) > 0
    assert float(g2[~visible].abs().sum()) == 0


@pytest.mark.parametrize("model", ["pinhole", "ortho"])
def test_needles_across_tiles_match_reference(camera, model):
    """Long thin rotated Gaussians crossing tile borders: the rows of their bounding box where
    the ellipse misses a tile are skipped, which must not drop a pixel or a gradient."""
    g = torch.Generator().manual_seed(7)
    n = 60
    means = torch.randn(n, 3, generator=g) * torch.tensor([0.5, 0.4, 0.2]) + torch.tensor(
        [0.0, 0.0, 4.0]
    )
    quats = torch.randn(n, 4, generator=g)
    scales = torch.stack(
        [torch.rand(n, generator=g) * 0.5 + 0.3, torch.full((n,), 0.015), torch.full((n,), 0.015)],
        dim=1,
    )
    opacities = torch.rand(n, generator=g) * 0.6 + 0.3
    colors = torch.rand(n, 3, generator=g)
    params = [means, quats, scales, opacities, colors]
    K = camera[f"K_{model}"]
    args = (camera["viewmat"], K, camera["width"], camera["height"], model)
    img, alpha, info, grads = _run(params, *args, "cpu", torch.float32)
    img_r, alpha_r, _, grads_r = _run(params, *args, "torch", torch.float64)
    assert info["n_isect"] > 3 * info["n_visible"]  # most needles span several tiles
    torch.testing.assert_close(img.double(), img_r, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(alpha.double(), alpha_r, atol=1e-5, rtol=1e-4)
    for name, gc, gr in zip(NAMES, grads, grads_r, strict=False):
        assert _rel(gc, gr) < 1e-3, f"{model} d{name}: rel err {_rel(gc, gr):.2e}"
