"""The fused CPU photometric loss and blur against plain torch autograd."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from worker.splat.losses import SSIM, l1_dssim, psnr
from worker.splat.sh import eval_sh, sh_to_colors


def _torch_ssim(x: torch.Tensor, y: torch.Tensor, ssim: SSIM) -> torch.Tensor:
    def blur(t: torch.Tensor) -> torch.Tensor:
        c = t.shape[1]
        kx = ssim._kx.to(t.dtype).expand(c, 1, 1, -1)
        ky = ssim._ky.to(t.dtype).expand(c, 1, -1, 1)
        return F.conv2d(F.conv2d(t, kx, padding=(0, 5), groups=c), ky, padding=(5, 0), groups=c)

    ref = SSIM()
    ref._blur = blur  # type: ignore[method-assign]
    return ref(x, y)


def test_blur_matches_conv2d():
    from worker.splat._jit import train_kernels

    x = np.random.default_rng(0).random((4, 23, 37), dtype=np.float32)
    g = SSIM()._g.numpy()
    out = np.empty_like(x)
    train_kernels().blur_separable(x, g, out)
    t = torch.from_numpy(x)[None]
    ref = F.conv2d(F.conv2d(t, torch.from_numpy(g).reshape(1, 1, 1, 11).expand(4, 1, 1, -1),
                            padding=(0, 5), groups=4),
                   torch.from_numpy(g).reshape(1, 1, 11, 1).expand(4, 1, -1, 1),
                   padding=(5, 0), groups=4)  # fmt: skip
    np.testing.assert_allclose(out, ref[0].numpy(), atol=1e-6)


def test_fused_l1_dssim_value_and_gradient():
    gen = torch.Generator().manual_seed(0)
    y = torch.rand(30, 41, 3, generator=gen, dtype=torch.float64)
    x0 = (y + 0.2 * torch.randn(30, 41, 3, generator=gen, dtype=torch.float64)).clamp(0, 1)
    ssim = SSIM()
    x = x0.clone().requires_grad_(True)
    loss = l1_dssim(x, y, 0.2, ssim)
    loss.backward()
    xr = x0.clone().requires_grad_(True)
    ref = 0.8 * (xr - y).abs().mean() + 0.2 * (1 - _torch_ssim(xr, y, ssim))
    ref.backward()
    torch.testing.assert_close(loss, ref, atol=1e-6, rtol=1e-5)
    rel = float((x.grad - xr.grad).norm() / xr.grad.norm())
    assert rel < 1e-4
    assert abs(float(SSIM()(y, y)) - 1.0) < 1e-6


def test_psnr():
    a = torch.zeros(4, 4, 3)
    assert abs(psnr(a + 0.1, a) - 20.0) < 1e-4
    assert psnr(a, a) == float("inf")


def test_sh_degree0_and_gradients_flow():
    gen = torch.Generator().manual_seed(0)
    sh = torch.randn(7, 16, 3, generator=gen, requires_grad=True)
    means = torch.randn(7, 3, generator=gen)
    vm = torch.eye(4)
    c0 = sh_to_colors(sh[:, :1], means, vm, 0)
    torch.testing.assert_close(c0, torch.clamp_min(0.28209479177387814 * sh[:, 0] + 0.5, 0))
    c3 = sh_to_colors(sh, means, vm, 3)
    c3.sum().backward()
    assert float(sh.grad[:, 15].abs().sum()) > 0
    # Band l of a real SH basis is orthogonal to band 0 over the sphere: average of the
    # degree-1..3 terms over many directions vanishes.
    dirs = torch.nn.functional.normalize(torch.randn(20000, 3, generator=gen), dim=1)
    coeffs = torch.zeros(20000, 16, 1)
    coeffs[:, 1:] = 1.0
    assert float(eval_sh(3, coeffs, dirs).mean().abs()) < 0.05


def test_sh_colors_kernel_matches_torch_values_and_gradients():
    """The numba SH path against sh_to_colors (no direction gradient), every degree, both
    camera models, including clamped (negative) colours."""
    from worker.splat.cameras import look_at
    from worker.splat.sh import sh_colors

    gen = torch.Generator().manual_seed(3)
    n = 257
    means = torch.randn(n, 3, generator=gen) * 2.0
    vm = look_at(torch.tensor([3.0, -4.0, 5.0]), torch.tensor([0.2, 0.1, 0.0]))
    w = torch.randn(n, 3, generator=gen)
    for model in ("pinhole", "ortho"):
        for degree in range(4):
            dc = torch.randn(n, 1, 3, generator=gen).requires_grad_(True)
            rest = (0.5 * torch.randn(n, 15, 3, generator=gen)).requires_grad_(True)
            got = sh_colors(dc, rest, means, vm, degree, model)
            assert bool((got == 0).any()) and bool((got > 0).any())  # both branches exercised
            (got * w).sum().backward()
            dc_r = dc.detach().clone().requires_grad_(True)
            rest_r = rest.detach().clone().requires_grad_(True)
            sh = torch.cat([dc_r, rest_r], dim=1)
            ref = sh_to_colors(sh, means, vm, degree, model, direction_grad=False)
            (ref * w).sum().backward()
            torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(dc.grad, dc_r.grad, atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(rest.grad, rest_r.grad, atol=1e-5, rtol=1e-5)
            k = (degree + 1) ** 2 - 1
            assert float(rest.grad[:, k:].abs().sum()) == 0.0
