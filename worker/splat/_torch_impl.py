"""Naive pure-PyTorch twin of the rasterizer: the executable specification.

Autograd provides the gradients, so this is the oracle the compiled backend is tested against
(run it in float64) and the baseline the benchmarks compare with. It takes the same discrete
decisions as the kernels (culling, 3-sigma tile rectangles, depth order, alpha thresholds, early
termination) and loops over 16x16 tiles so memory stays bounded by pixels-per-tile x
Gaussians-per-tile, never pixels x Gaussians.
"""

from __future__ import annotations

from typing import Any

import torch

from worker.splat.constants import ALPHA_MAX, ALPHA_MIN, EPS2D, T_EPS, TILE, fov_limits
from worker.splat.rasterization import RasterInputs, tile_info
from worker.splat.rotations import quat_to_rotmat


def project(inp: RasterInputs) -> tuple[torch.Tensor, ...]:
    """means2d [N,2], conics [N,3], depths [N], radii [N] (0 = culled), tile rects [N,4]."""
    means, quats, scales, width, height = inp.means, inp.quats, inp.scales, inp.width, inp.height
    dt = means.dtype
    viewmat = inp.viewmat.to(dt)
    K = inp.K.to(dt)
    rot_w = viewmat[:3, :3]
    p = means @ rot_w.T + viewmat[:3, 3]
    x, y, z = p.unbind(-1)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    rot = quat_to_rotmat(quats)
    m = rot * scales[:, None, :]
    wm = rot_w @ m
    cov_c = wm @ wm.transpose(1, 2)
    n = means.shape[0]
    jac = torch.zeros(n, 2, 3, dtype=dt)
    if inp.ortho:
        jac[:, 0, 0] = fx
        jac[:, 1, 1] = fy
        u = fx * x + cx
        v = fy * y + cy
    else:
        zs = torch.where(z > 0, z, torch.ones_like(z))  # keeps culled rows finite
        lim_xn, lim_xp, lim_yn, lim_yp = fov_limits(width, height, fx, fy, cx, cy)
        tx = zs * torch.clamp(x / zs, -lim_xn, lim_xp)
        ty = zs * torch.clamp(y / zs, -lim_yn, lim_yp)
        jac = torch.stack(
            [
                fx / zs, torch.zeros_like(zs), -fx * tx / zs**2,
                torch.zeros_like(zs), fy / zs, -fy * ty / zs**2,
            ],
            dim=-1,
        ).reshape(n, 2, 3)  # fmt: skip
        u = fx * x / zs + cx
        v = fy * y / zs + cy
    cov2d = jac @ cov_c @ jac.transpose(1, 2) + EPS2D * torch.eye(2, dtype=dt)
    a, b, c = cov2d[:, 0, 0], cov2d[:, 0, 1], cov2d[:, 1, 1]
    det = a * c - b * b
    ok = (z >= inp.near_plane) & (det > 0)
    det_s = torch.where(ok, det, torch.ones_like(det))
    conics = torch.stack([c / det_s, -b / det_s, a / det_s], dim=-1)
    means2d = torch.stack([u, v], dim=-1)
    with torch.no_grad():
        mid = 0.5 * (a + c)
        lam = mid + torch.sqrt(torch.clamp(mid * mid - det, min=0.1))
        rad = torch.ceil(3.0 * torch.sqrt(lam))
        ok = ok & (u + rad > 0) & (u - rad < width) & (v + rad > 0) & (v - rad < height)
        tiles_x = (width + TILE - 1) // TILE
        tiles_y = (height + TILE - 1) // TILE
        tx0 = torch.floor((u - rad) / TILE).clamp(0, tiles_x)
        tx1 = torch.ceil((u + rad) / TILE).clamp(0, tiles_x)
        ty0 = torch.floor((v - rad) / TILE).clamp(0, tiles_y)
        ty1 = torch.ceil((v + rad) / TILE).clamp(0, tiles_y)
        ok = ok & (tx1 > tx0) & (ty1 > ty0)
        rects = torch.stack([tx0, ty0, tx1, ty1], dim=-1).to(torch.int32) * ok[:, None]
        radii = torch.where(ok, rad, torch.zeros_like(rad)).to(torch.int32)
    keep = ok[:, None].to(dt)
    return means2d * keep, conics * keep, z.detach(), radii, rects


def composite(
    means2d: torch.Tensor,  # [N, 2]
    conics: torch.Tensor,  # [N, 3]
    opacities: torch.Tensor,  # [N]
    colors: torch.Tensor,  # [N, D]
    depths: torch.Tensor,  # [N]
    radii: torch.Tensor,  # [N]
    rects: torch.Tensor,  # [N, 4]
    width: int,
    height: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Colour [H,W,D] (no background) and alpha [H,W,1], one 16x16 tile at a time."""
    dt = colors.dtype
    dch = colors.shape[1]
    tiles_x = (width + TILE - 1) // TILE
    tiles_y = (height + TILE - 1) // TILE
    rows: list[torch.Tensor] = []
    alpha_rows: list[torch.Tensor] = []
    order = torch.argsort(depths.detach(), stable=True)
    vis = radii[order] > 0
    order = order[vis]
    r = rects[order]
    for ty in range(tiles_y):
        y0, y1 = ty * TILE, min((ty + 1) * TILE, height)
        row_c: list[torch.Tensor] = []
        row_a: list[torch.Tensor] = []
        for tx in range(tiles_x):
            x0, x1 = tx * TILE, min((tx + 1) * TILE, width)
            hit = (r[:, 0] <= tx) & (tx < r[:, 2]) & (r[:, 1] <= ty) & (ty < r[:, 3])
            ids = order[hit]
            th, tw = y1 - y0, x1 - x0
            if ids.numel() == 0:
                row_c.append(torch.zeros(th, tw, dch, dtype=dt))
                row_a.append(torch.zeros(th, tw, 1, dtype=dt))
                continue
            py, px = torch.meshgrid(
                torch.arange(y0, y1, dtype=dt) + 0.5,
                torch.arange(x0, x1, dtype=dt) + 0.5,
                indexing="ij",
            )
            dx = means2d[ids, 0][None, :] - px.reshape(-1, 1)  # [P, G]
            dy = means2d[ids, 1][None, :] - py.reshape(-1, 1)
            ca, cb, cc = conics[ids].unbind(-1)
            sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
            alpha = torch.clamp(opacities[ids] * torch.exp(-sigma), max=ALPHA_MAX)
            alpha = torch.where((sigma >= 0) & (alpha >= ALPHA_MIN), alpha, 0.0)
            with torch.no_grad():
                keep = torch.cumprod(1 - alpha, dim=1) >= T_EPS  # a prefix of each row
            alpha = alpha * keep
            trans = torch.cumprod(1 - alpha, dim=1)
            t_before = torch.cat([torch.ones_like(trans[:, :1]), trans[:, :-1]], dim=1)
            col = (alpha * t_before) @ colors[ids]
            row_c.append(col.reshape(th, tw, dch))
            row_a.append((1 - trans[:, -1]).reshape(th, tw, 1))
        rows.append(torch.cat(row_c, dim=1))
        alpha_rows.append(torch.cat(row_a, dim=1))
    # The zero terms keep both outputs in the autograd graph when nothing is visible.
    zero = 0.0 * (means2d.sum() + conics.sum() + opacities.sum() + colors.sum())
    return torch.cat(rows, dim=0) + zero, torch.cat(alpha_rows, dim=0) + zero


def rasterize_torch(x: RasterInputs) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
    means2d, conics, depths, radii, rects = project(x)
    color, alpha = composite(
        means2d, conics, x.opacities, x.colors, depths, radii, rects, x.width, x.height
    )
    n_isect = int(((rects[:, 2] - rects[:, 0]) * (rects[:, 3] - rects[:, 1])).sum())
    return color, alpha, tile_info(means2d, conics, depths, radii, rects, n_isect)
