"""numba kernels of the CPU trainer: fused Adam, SH colours, the L1 + D-SSIM loss terms and
the separable Gaussian blur they are built on.

Each replaces a chain of small torch/numpy ops (and, for SH, their autograd backward) whose
per-op overhead and memory passes dominated a CPU training step once the rasterizer was
compiled. The torch versions (``sh.sh_to_colors``, ``losses.SSIM``, torch Adam arithmetic)
stay the specification; tests compare both.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from worker.numba_cache import ensure_cache_dir
from worker.splat.sh import C0, C1, C2, C3

ensure_cache_dir(__file__)  # before the cache=True kernels below

_F0 = np.float32(0.0)
_F05 = np.float32(0.5)
_F1 = np.float32(1.0)
_F2 = np.float32(2.0)
_C0 = np.float32(C0)
_C1 = np.float32(C1)
_C2 = tuple(np.float32(c) for c in C2)
_C3 = tuple(np.float32(c) for c in C3)


@njit(parallel=True, fastmath=True, cache=True)
def adam_step(p, g, m, v, b1, b2, step, bc2, eps):
    """One Adam update of flat float32 arrays in place (torch.optim.Adam's arithmetic):
    m = b1 m + (1-b1) g; v = b2 v + (1-b2) g^2; p -= step * m / (sqrt(v) / bc2 + eps)."""
    for i in prange(p.shape[0]):
        gi = g[i]
        mi = b1 * m[i] + (_F1 - b1) * gi
        vi = b2 * v[i] + (_F1 - b2) * gi * gi
        m[i] = mi
        v[i] = vi
        p[i] -= step * mi / (math.sqrt(vi) / bc2 + eps)


@njit(inline="always", fastmath=True)
def _sh_basis(x, y, z):
    """Real SH basis values 1..15 (degree 1-3, 3DGS signs) at unit direction (x, y, z);
    basis 0 is the constant C0. Callers use the first (degree+1)^2 - 1."""
    xx = x * x
    yy = y * y
    zz = z * z
    return (
        -_C1 * y,
        _C1 * z,
        -_C1 * x,
        _C2[0] * x * y,
        _C2[1] * y * z,
        _C2[2] * (_F2 * zz - xx - yy),
        _C2[3] * x * z,
        _C2[4] * (xx - yy),
        _C3[0] * y * (np.float32(3.0) * xx - yy),
        _C3[1] * x * y * z,
        _C3[2] * y * (np.float32(4.0) * zz - xx - yy),
        _C3[3] * z * (_F2 * zz - np.float32(3.0) * xx - np.float32(3.0) * yy),
        _C3[4] * x * (np.float32(4.0) * zz - xx - yy),
        _C3[5] * z * (xx - yy),
        _C3[6] * x * (xx - yy),
    )


@njit(inline="always", fastmath=True)
def _view_dir(means, i, campos, fwd, ortho):
    if ortho:
        return fwd[0], fwd[1], fwd[2]
    dx = means[i, 0] - campos[0]
    dy = means[i, 1] - campos[1]
    dz = means[i, 2] - campos[2]
    # F.normalize's eps: a Gaussian at the camera centre gets a zero direction.
    r = _F1 / max(math.sqrt(dx * dx + dy * dy + dz * dz), np.float32(1e-12))
    return dx * r, dy * r, dz * r


_BLOCK = 256  # Gaussians per parallel task in the SH kernels


@njit(inline="always", fastmath=True)
def _fill_basis(means, i, campos, fwd, ortho, basis):
    x, y, z = _view_dir(means, i, campos, fwd, ortho)
    b = _sh_basis(x, y, z)
    for k in range(15):  # unrolled: a tuple indexed by a runtime k compiles to a switch
        basis[k] = b[k]


@njit(parallel=True, fastmath=True, cache=True)
def sh_colors_fwd(sh_dc, sh_rest, means, campos, fwd, ortho, degree, out):
    """out[N, D] = max(sum_k basis_k(dir) sh_k + 0.5, 0); sh_dc [N, 1, D], sh_rest [N, R, D]."""
    n, dch = out.shape
    nr = (degree + 1) * (degree + 1) - 1
    for blk in prange((n + _BLOCK - 1) // _BLOCK):
        basis = np.empty(15, np.float32)
        for i in range(blk * _BLOCK, min(n, (blk + 1) * _BLOCK)):
            _fill_basis(means, i, campos, fwd, ortho, basis)
            for d in range(dch):
                acc = _C0 * sh_dc[i, 0, d]
                for k in range(nr):
                    acc += basis[k] * sh_rest[i, k, d]
                out[i, d] = max(acc + _F05, _F0)


@njit(parallel=True, fastmath=True, cache=True)
def sh_colors_bwd(colors, g_colors, means, campos, fwd, ortho, degree, g_dc, g_rest):
    """Gradients of ``sh_colors_fwd`` w.r.t. sh_dc and sh_rest (not through the direction).

    ``colors`` is the forward output: 0 marks the clamped entries, which get no gradient.
    Columns of ``g_rest`` beyond the degree are zeroed.
    """
    n, dch = colors.shape
    nr = (degree + 1) * (degree + 1) - 1
    r = g_rest.shape[1]
    for blk in prange((n + _BLOCK - 1) // _BLOCK):
        basis = np.empty(15, np.float32)
        for i in range(blk * _BLOCK, min(n, (blk + 1) * _BLOCK)):
            _fill_basis(means, i, campos, fwd, ortho, basis)
            for k in range(nr):
                for d in range(dch):
                    g = g_colors[i, d] if colors[i, d] > _F0 else _F0
                    g_rest[i, k, d] = basis[k] * g
            for k in range(nr, r):
                for d in range(dch):
                    g_rest[i, k, d] = _F0
            for d in range(dch):
                g_dc[i, 0, d] = _C0 * (g_colors[i, d] if colors[i, d] > _F0 else _F0)


@njit(parallel=True, fastmath=True, cache=True)
def ssim_inputs(image, target, out):
    """out [3C, H, W] = (x, x^2, x y) channel-first, from [H, W, C] image x and target y."""
    h, w, c = image.shape
    for py in prange(h):
        for d in range(c):
            for px in range(w):
                x = image[py, px, d]
                out[d, py, px] = x
                out[c + d, py, px] = x * x
                out[2 * c + d, py, px] = x * target[py, px, d]


@njit(parallel=True, fastmath=True, cache=True)
def ssim_terms(blurred, image, target, mu_y, var_y, c1, c2, g_maps):
    """SSIM map terms from the window statistics; returns (sum of SSIM, sum of |x - y|).

    ``blurred`` [3C, H, W] holds the windowed means of (x, x^2, x y); ``mu_y``/``var_y``
    [C, H, W] the target's. ``g_maps`` [3C, H, W] receives dSSIM/d(mu_x, E[x^2], E[xy]) per
    pixel, which blurred once more (the window is self-adjoint) and combined with x and y give
    dSSIM/dx (``ssim_grad``).
    """
    h, w, c = image.shape
    ssum = np.zeros(h, np.float64)
    lsum = np.zeros(h, np.float64)
    for py in prange(h):
        s_row = 0.0
        l_row = 0.0
        for d in range(c):
            for px in range(w):
                mx = blurred[d, py, px]
                mxx = blurred[c + d, py, px]
                mxy = blurred[2 * c + d, py, px]
                my = mu_y[d, py, px]
                vy = var_y[d, py, px]
                a = _F2 * mx * my + c1
                b = _F2 * (mxy - mx * my) + c2
                cc = mx * mx + my * my + c1
                dd = (mxx - mx * mx) + vy + c2
                inv = _F1 / (cc * dd)
                s = a * b * inv
                s_row += s
                l_row += abs(image[py, px, d] - target[py, px, d])
                ds_da = b * inv
                ds_db = a * inv
                ds_dc = -s / cc
                ds_dd = -s / dd
                g_maps[d, py, px] = _F2 * my * (ds_da - ds_db) + _F2 * mx * (ds_dc - ds_dd)
                g_maps[c + d, py, px] = ds_dd
                g_maps[2 * c + d, py, px] = _F2 * ds_db
        ssum[py] = s_row
        lsum[py] = l_row
    return ssum.sum(), lsum.sum()


@njit(parallel=True, fastmath=True, cache=True)
def ssim_grad(blurred_g, image, target, w_ssim, w_l1, out):
    """out [H, W, C] = w_ssim * dSSIM/dx + w_l1 * sign(x - y), from the blurred ``g_maps``."""
    h, w, c = image.shape
    for py in prange(h):
        for px in range(w):
            for d in range(c):
                x = image[py, px, d]
                y = target[py, px, d]
                diff = x - y
                sgn = _F1 if diff > _F0 else (-_F1 if diff < _F0 else _F0)
                gs = (
                    blurred_g[d, py, px]
                    + _F2 * x * blurred_g[c + d, py, px]
                    + y * blurred_g[2 * c + d, py, px]
                )
                out[py, px, d] = w_ssim * gs + w_l1 * sgn


@njit(parallel=True, fastmath=True, cache=True)
def blur_separable(x, g, out):
    """Zero-padded separable correlation of x [C, H, W] with the odd symmetric 1D kernel g.

    Being symmetric, the operation is self-adjoint: its backward is the same call on the grad.
    Taps are the outer loop and the buffers flat with unsigned indices, so the inner loops run
    over contiguous pixels and vectorise (8x faster than 3D indexing here).
    """
    c, h, w = x.shape
    r = g.shape[0] // 2
    xf = x.reshape(c * h * w)
    tf = np.zeros(c * h * w, np.float32)
    of = out.reshape(c * h * w)
    for cy in prange(c * h):
        base = cy * w
        for k in range(2 * r + 1):
            gk = g[k]
            off = k - r
            for xo in range(max(0, -off), min(w, w - off)):
                tf[np.uint64(base + xo)] += gk * xf[np.uint64(base + xo + off)]
    for cy in prange(c * h):
        y = cy % h
        base = cy * w
        for xo in range(w):
            of[np.uint64(base + xo)] = 0.0
        for k in range(max(0, r - y), min(2 * r + 1, h + r - y)):
            gk = g[k]
            src = base + (k - r) * w
            for xo in range(w):
                of[np.uint64(base + xo)] += gk * tf[np.uint64(src + xo)]
