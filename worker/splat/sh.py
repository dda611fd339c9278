"""Real spherical harmonics (3DGS convention), evaluated in torch so autograd differentiates them."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch.autograd.function import once_differentiable

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
      0.5462742152960396)  # fmt: skip
C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
      -0.4570457994644658, 1.445305721320277, -0.5900435899266435)  # fmt: skip


def num_sh_bases(degree: int) -> int:
    return (degree + 1) ** 2


def rgb_to_sh(rgb: torch.Tensor) -> torch.Tensor:
    """DC coefficient whose evaluation gives ``rgb`` (the inverse of the +0.5 offset)."""
    return (rgb - 0.5) / C0


def sh_basis(degree: int, dirs: torch.Tensor) -> torch.Tensor:  # [N, 3] -> [N, (degree+1)^2]
    """Real SH basis functions (3DGS sign convention) at unit directions."""
    if not 0 <= degree <= 3:
        raise ValueError(f"SH degree must be 0..3, got {degree}")
    x, y, z = dirs.unbind(-1)
    cols = [torch.full_like(x, C0)]
    if degree >= 1:
        cols += [-C1 * y, C1 * z, -C1 * x]
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        cols += [C2[0] * xy, C2[1] * yz, C2[2] * (2.0 * zz - xx - yy), C2[3] * xz,
                 C2[4] * (xx - yy)]  # fmt: skip
    if degree >= 3:
        cols += [
            C3[0] * y * (3.0 * xx - yy),
            C3[1] * xy * z,
            C3[2] * y * (4.0 * zz - xx - yy),
            C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy),
            C3[4] * x * (4.0 * zz - xx - yy),
            C3[5] * z * (xx - yy),
            C3[6] * x * (xx - yy),
        ]
    return torch.stack(cols, dim=-1)


def eval_sh(
    degree: int,
    sh: torch.Tensor,  # [N, K, D], K >= (degree + 1)^2
    dirs: torch.Tensor,  # [N, 3] unit view directions (camera -> Gaussian)
) -> torch.Tensor:  # [N, D]
    """Sum of the first (degree+1)^2 SH bands, without the 3DGS +0.5 offset.

    One batched product with the basis: autograd then needs a single op's backward instead of
    dozens of [N, D] elementwise ones (the difference dominated CPU training time).
    """
    k = num_sh_bases(degree)
    if sh.shape[1] < k:
        raise ValueError(f"degree {degree} needs {k} SH coefficients")
    basis = sh_basis(degree, dirs).to(sh.dtype)
    return torch.bmm(basis[:, None, :], sh[:, :k]).squeeze(1)


def sh_to_colors(
    sh: torch.Tensor,  # [N, K, D]
    means: torch.Tensor,  # [N, 3]
    viewmat: torch.Tensor,  # [4, 4] world-to-camera
    degree: int,
    camera_model: str = "pinhole",
    direction_grad: bool = True,
) -> torch.Tensor:  # [N, D]
    """View-dependent colours for ``rasterize``: clamp_min(SH(dir) + 0.5, 0) as in 3DGS/gsplat.

    Directions run from the camera centre to each Gaussian (pinhole); under an orthographic
    camera all rays are parallel, so every Gaussian sees the camera's forward axis.
    ``direction_grad=False`` stops the gradient through the view direction into ``means``
    (cheaper; the trainer uses it, the term is tiny next to the rasterizer's).
    """
    if degree == 0:
        return torch.clamp_min(C0 * sh[:, 0] + 0.5, 0.0)
    rot = viewmat[:3, :3].to(means.dtype)
    if camera_model == "ortho":
        dirs = rot[2].expand_as(means)
    else:
        centre = -rot.T @ viewmat[:3, 3].to(means.dtype)
        dirs = torch.nn.functional.normalize(
            (means if direction_grad else means.detach()) - centre, dim=-1
        )
    return torch.clamp_min(eval_sh(degree, sh, dirs) + 0.5, 0.0)


class _SHColorsCPU(torch.autograd.Function):
    """``sh_colors`` by the numba kernels; gradients to sh_dc and sh_rest only."""

    @staticmethod
    def forward(
        ctx: Any,
        sh_dc: torch.Tensor,  # [N, 1, D]
        sh_rest: torch.Tensor,  # [N, R, D]
        means: torch.Tensor,  # [N, 3]
        viewmat: torch.Tensor,  # [4, 4]
        degree: int,
        ortho: bool,
    ) -> torch.Tensor:
        from worker.splat._cpu import _np
        from worker.splat._jit import train_kernels

        rot = viewmat[:3, :3].detach().to(torch.float32)
        campos = -rot.T @ viewmat[:3, 3].detach().to(torch.float32)
        # Shared by both kernels: the view direction of each Gaussian is recomputed, not stored.
        args = (_np(means), _np(campos), _np(rot[2]), ortho, degree)
        out = np.empty((sh_dc.shape[0], sh_dc.shape[2]), np.float32)
        train_kernels().sh_colors_fwd(_np(sh_dc), _np(sh_rest), *args, out)
        ctx.args, ctx.out, ctx.rest_shape = args, out, tuple(sh_rest.shape)
        return torch.from_numpy(out)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, g: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        from worker.splat._cpu import _np
        from worker.splat._jit import train_kernels

        n, r, d = ctx.rest_shape
        g_dc = np.empty((n, 1, d), np.float32)
        g_rest = np.empty((n, r, d), np.float32)
        train_kernels().sh_colors_bwd(ctx.out, _np(g), *ctx.args, g_dc, g_rest)
        return torch.from_numpy(g_dc), torch.from_numpy(g_rest), None, None, None, None


def sh_colors(
    sh_dc: torch.Tensor,  # [N, 1, D]
    sh_rest: torch.Tensor,  # [N, R, D], R >= (degree + 1)^2 - 1
    means: torch.Tensor,  # [N, 3]
    viewmat: torch.Tensor,  # [4, 4] world-to-camera
    degree: int,
    camera_model: str = "pinhole",
) -> torch.Tensor:  # [N, D]
    """``sh_to_colors`` of the coefficients [sh_dc, sh_rest] without the direction gradient,
    taking the two coefficient blocks separately (the trainer's layout, no concatenation).

    On CPU float32 tensors one numba kernel computes the colours and one their gradient; the
    torch version (anywhere else) is the specification it is tested against.
    """
    if not 0 <= degree <= 3:
        raise ValueError(f"SH degree must be 0..3, got {degree}")
    if degree and sh_rest.shape[1] < num_sh_bases(degree) - 1:
        raise ValueError(f"degree {degree} needs {num_sh_bases(degree) - 1} sh_rest coefficients")
    cpu = all(t.device.type == "cpu" and t.dtype == torch.float32 for t in (sh_dc, sh_rest, means))
    if cpu and sh_dc.shape[0]:
        return _SHColorsCPU.apply(sh_dc, sh_rest, means, viewmat, degree, camera_model == "ortho")
    if degree == 0:
        return sh_to_colors(sh_dc, means, viewmat, 0)
    sh = torch.cat([sh_dc, sh_rest[:, : num_sh_bases(degree) - 1]], dim=1)
    return sh_to_colors(sh, means, viewmat, degree, camera_model, direction_grad=False)
