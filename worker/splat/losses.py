"""Image losses of 3DGS: L1 and SSIM (11x11 Gaussian window, sigma 1.5) in torch."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

_C1 = 0.01**2
_C2 = 0.03**2


class _BlurCPU(torch.autograd.Function):
    """Separable Gaussian blur by a numba kernel: torch's depthwise conv2d (and especially its
    backward) is ~10x slower on CPU. The blur is self-adjoint, so backward blurs the gradient."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:  # [C, H, W], [K]
        ctx.g = g
        return _blur_np(x, g)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        return _blur_np(grad, ctx.g), None


def _blur_np(x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    from worker.splat._jit import train_kernels

    xn = x.detach().to(torch.float32).contiguous().numpy()
    out = np.empty_like(xn)
    train_kernels().blur_separable(xn, g.numpy(), out)
    return torch.from_numpy(out).to(x.dtype)


def _gauss1d(size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float32) - size // 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


class SSIM:
    """SSIM with a separable Gaussian window; statistics of a fixed target can be cached.

    Zero padding at the borders, as in the 3DGS reference implementation.
    """

    def __init__(self, channels: int = 3, size: int = 11, sigma: float = 1.5) -> None:
        g = _gauss1d(size, sigma)
        self._g = g
        self.pad = size // 2
        self.channels = channels
        self._kx = g.reshape(1, 1, 1, size)
        self._ky = g.reshape(1, 1, size, 1)

    def to(self, device: torch.device | str) -> SSIM:
        self._kx = self._kx.to(device)
        self._ky = self._ky.to(device)
        return self

    def _blur(self, x: torch.Tensor) -> torch.Tensor:  # [1, C, H, W]
        if x.device.type == "cpu":
            return _BlurCPU.apply(x[0], self._g)[None]
        c = x.shape[1]
        x = F.conv2d(x, self._kx.expand(c, 1, 1, -1), padding=(0, self.pad), groups=c)
        return F.conv2d(x, self._ky.expand(c, 1, -1, 1), padding=(self.pad, 0), groups=c)

    def target_stats(self, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mu_y, var_y) of an [H, W, C] target image."""
        y = y.permute(2, 0, 1)[None]
        mu, m2 = self._blur(torch.cat([y, y * y], dim=1)).chunk(2, dim=1)
        return mu, m2 - mu * mu

    def __call__(
        self,
        x: torch.Tensor,  # [H, W, C]
        y: torch.Tensor,  # [H, W, C]
        stats: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Mean SSIM of x against y (``stats``: cached ``target_stats(y)``)."""
        mu_y, var_y = self.target_stats(y) if stats is None else stats
        x = x.permute(2, 0, 1)[None]
        yy = y.permute(2, 0, 1)[None]
        mu_x, m_xx, m_xy = self._blur(torch.cat([x, x * x, x * yy], dim=1)).chunk(3, dim=1)
        var_x = m_xx - mu_x * mu_x
        cov = m_xy - mu_x * mu_y
        num = (2 * mu_x * mu_y + _C1) * (2 * cov + _C2)
        den = (mu_x * mu_x + mu_y * mu_y + _C1) * (var_x + var_y + _C2)
        return (num / den).mean()


def psnr(x: torch.Tensor, y: torch.Tensor) -> float:
    mse = float(((x.detach().clamp(0, 1) - y) ** 2).mean())
    return float("inf") if mse == 0 else -10.0 * torch.log10(torch.tensor(mse)).item()


class _L1DSSIMCPU(torch.autograd.Function):
    """(1 - lam) L1 + lam (1 - SSIM) with an analytic backward, by numba kernels.

    Through autograd the same loss costs ~20 elementwise ops on [9, H, W] plus their backward;
    fused, it is two parallel passes and one blur each way. The per-pixel derivative maps are
    computed in the forward pass (they do not depend on the incoming gradient, only scale
    with it), so the backward is one blur and one pass.
    """

    @staticmethod
    def forward(
        ctx: Any,
        image: torch.Tensor,  # [H, W, C]
        target: torch.Tensor,  # [H, W, C]
        mu_y: torch.Tensor,  # [1, C, H, W]
        var_y: torch.Tensor,  # [1, C, H, W]
        lam: float,
        g: torch.Tensor,  # [K]
    ) -> torch.Tensor:
        from worker.splat._jit import train_kernels

        tk = train_kernels()
        x = image.detach().to(torch.float32).contiguous().numpy()
        y = target.to(torch.float32).contiguous().numpy()
        h, w, c = x.shape
        stacked = np.empty((3 * c, h, w), np.float32)
        tk.ssim_inputs(x, y, stacked)
        blurred = np.empty_like(stacked)
        gk = g.to(torch.float32).numpy()
        tk.blur_separable(stacked, gk, blurred)
        g_maps = stacked  # reused: the inputs are no longer needed
        my = mu_y[0].to(torch.float32).contiguous().numpy()
        vy = var_y[0].to(torch.float32).contiguous().numpy()
        s_sum, l1_sum = tk.ssim_terms(blurred, x, y, my, vy, np.float32(_C1), np.float32(_C2),
                                      g_maps)  # fmt: skip
        n = x.size
        loss = (1.0 - lam) * l1_sum / n + lam * (1.0 - s_sum / n)
        ctx.saved = (x, y, g_maps, blurred, gk)
        ctx.lam, ctx.dtype = lam, image.dtype
        return torch.tensor(float(loss), dtype=image.dtype)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        from worker.splat._jit import train_kernels

        x, y, g_maps, buf, gk = ctx.saved
        lam, go = ctx.lam, float(grad)
        n = x.size
        train_kernels().blur_separable(g_maps, gk, buf)
        out = np.empty_like(x)
        train_kernels().ssim_grad(buf, x, y, np.float32(-lam * go / n),
                                  np.float32((1.0 - lam) * go / n), out)  # fmt: skip
        return torch.from_numpy(out).to(ctx.dtype), None, None, None, None, None


def l1_dssim(
    image: torch.Tensor,  # [H, W, C]
    target: torch.Tensor,  # [H, W, C]
    lam: float = 0.2,
    ssim: SSIM | None = None,
    stats: tuple[torch.Tensor, torch.Tensor] | None = None,  # ssim.target_stats(target)
) -> torch.Tensor:
    """The 3DGS photometric loss (1 - lam) * L1 + lam * (1 - SSIM), differentiable in image."""
    ssim = ssim or SSIM(channels=image.shape[-1])
    if image.device.type != "cpu":
        l1 = (image - target).abs().mean()
        return (1.0 - lam) * l1 + lam * (1.0 - ssim(image, target, stats))
    mu_y, var_y = ssim.target_stats(target) if stats is None else stats
    return _L1DSSIMCPU.apply(image, target.detach(), mu_y, var_y, lam, ssim._g)
