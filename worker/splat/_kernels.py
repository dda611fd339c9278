"""numba kernels of the CPU rasterizer: projection, tile binning, compositing and their backward.

Where the time goes, stage by stage, and why ortho costs more than pinhole in bench/raster.py:
bench/README.md.

All kernels work on float32 numpy arrays. They are compiled on first call (``cache=True`` keeps the
machine code on disk between processes); importing this module compiles nothing.

Conventions shared with ``_torch_impl`` (which is the executable specification):
- quats are (w, x, y, z), normalised here; scales are linear; viewmat is world-to-camera (OpenCV).
- conics are (A, B, C) of the inverse 2D covariance [[A, B], [B, C]];
  sigma = 0.5 * (A dx^2 + C dy^2) + B dx dy with d = mean2d - pixel_centre.
- a pixel stops at the first Gaussian that would bring its transmittance below T_EPS; that
  Gaussian is not composited.
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import njit, prange, types
from numba.extending import intrinsic

from worker.numba_cache import ensure_cache_dir
from worker.splat.constants import ALPHA_MAX, ALPHA_MIN, EPS2D, T_EPS, TILE, fov_limits

ensure_cache_dir(__file__)  # before the cache=True kernels below

# float32 literals: a bare Python float would promote every expression it touches to float64.
_F0 = np.float32(0.0)
_F05 = np.float32(0.5)
_F1 = np.float32(1.0)
_AMAX = np.float32(ALPHA_MAX)
_AMIN = np.float32(ALPHA_MIN)
_TEPS = np.float32(T_EPS)
_EXP_CLAMP = np.float32(12.0)
_NEG_LOG2E = np.float32(-1.4426950408889634)
# 2^x - 1 on [-1/2, 1/2] (Cephes exp2f); with the exact 2^n, exp to < 4e-7 relative.
_P0 = np.float32(1.535336188319500e-4)
_P1 = np.float32(1.339887440266574e-3)
_P2 = np.float32(9.618437357674640e-3)
_P3 = np.float32(5.550332471162809e-2)
_P4 = np.float32(2.402264791363012e-1)
_P5 = np.float32(6.931472028550421e-1)

# fastmath lets LLVM contract/vectorise; projection and compositing use the same inline helpers so
# the forward and backward passes take the same accept/reject decisions on a Gaussian.
_FM = True


@njit(inline="always", fastmath=_FM)
def _quat_to_rot(qw, qx, qy, qz):
    return (
        1.0 - 2.0 * (qy * qy + qz * qz),
        2.0 * (qx * qy - qw * qz),
        2.0 * (qx * qz + qw * qy),
        2.0 * (qx * qy + qw * qz),
        1.0 - 2.0 * (qx * qx + qz * qz),
        2.0 * (qy * qz - qw * qx),
        2.0 * (qx * qz - qw * qy),
        2.0 * (qy * qz + qw * qx),
        1.0 - 2.0 * (qx * qx + qy * qy),
    )


@njit(inline="always", fastmath=_FM)
def _mm(a, b):
    """Row-major 3x3 product of 9-tuples."""
    return (
        a[0] * b[0] + a[1] * b[3] + a[2] * b[6],
        a[0] * b[1] + a[1] * b[4] + a[2] * b[7],
        a[0] * b[2] + a[1] * b[5] + a[2] * b[8],
        a[3] * b[0] + a[4] * b[3] + a[5] * b[6],
        a[3] * b[1] + a[4] * b[4] + a[5] * b[7],
        a[3] * b[2] + a[4] * b[5] + a[5] * b[8],
        a[6] * b[0] + a[7] * b[3] + a[8] * b[6],
        a[6] * b[1] + a[7] * b[4] + a[8] * b[7],
        a[6] * b[2] + a[7] * b[5] + a[8] * b[8],
    )


@njit(inline="always", fastmath=_FM)
def _t(a):
    return (a[0], a[3], a[6], a[1], a[4], a[7], a[2], a[5], a[8])


@njit(inline="always", fastmath=_FM)
def _rotation(viewmat):
    """The world-to-camera rotation of ``viewmat`` as a row-major 9-tuple."""
    return (
        viewmat[0, 0], viewmat[0, 1], viewmat[0, 2],
        viewmat[1, 0], viewmat[1, 1], viewmat[1, 2],
        viewmat[2, 0], viewmat[2, 1], viewmat[2, 2],
    )  # fmt: skip


@njit(inline="always", fastmath=_FM)
def _to_camera(w, viewmat, mx, my, mz):
    return (
        w[0] * mx + w[1] * my + w[2] * mz + viewmat[0, 3],
        w[3] * mx + w[4] * my + w[5] * mz + viewmat[1, 3],
        w[6] * mx + w[7] * my + w[8] * mz + viewmat[2, 3],
    )


@njit(inline="always", fastmath=_FM)
def _rot_scale(r, sx, sy, sz):
    """M = R diag(s), row-major: the covariance is M M^T."""
    return (
        r[0] * sx, r[1] * sy, r[2] * sz,
        r[3] * sx, r[4] * sy, r[5] * sz,
        r[6] * sx, r[7] * sy, r[8] * sz,
    )  # fmt: skip


@njit(inline="always", fastmath=_FM)
def _cov_camera(w, m):
    """The camera-space covariance (W M)(W M)^T as a row-major 9-tuple."""
    wm = _mm(w, m)
    return _mm(wm, _t(wm))


_fov_limits = njit(inline="always", fastmath=_FM)(fov_limits)


@njit(inline="always", fastmath=_FM)
def _jacobian(x, y, z, fx, fy, lim_xn, lim_xp, lim_yn, lim_yp, ortho):
    """Rows (j00, j02) and (j11, j12) of the 2x3 projection Jacobian plus clamp flags."""
    if ortho:
        return fx, 0.0, fy, 0.0, False, False
    rz = 1.0 / z
    ux = x * rz
    uy = y * rz
    cx_ = min(lim_xp, max(-lim_xn, ux))
    cy_ = min(lim_yp, max(-lim_yn, uy))
    return fx * rz, -fx * cx_ * rz, fy * rz, -fy * cy_ * rz, cx_ != ux, cy_ != uy


@njit(inline="always", fastmath=_FM)
def _cov2d(j00, j02, j11, j12, s):
    """J S J^T + EPS2D I for J = [[j00, 0, j02], [0, j11, j12]] and symmetric 9-tuple S."""
    a = j00 * (j00 * s[0] + j02 * s[2]) + j02 * (j00 * s[6] + j02 * s[8])
    b = j00 * (j11 * s[1] + j12 * s[2]) + j02 * (j11 * s[7] + j12 * s[8])
    c = j11 * (j11 * s[4] + j12 * s[5]) + j12 * (j11 * s[7] + j12 * s[8])
    return a + EPS2D, b, c + EPS2D


@njit(parallel=True, fastmath=_FM, cache=True)
def project_fwd(
    means, quats, scales, viewmat, fx, fy, cx, cy, width, height, near, ortho,
    means2d, conics, depths, radii, rects,
):  # fmt: skip
    """Per Gaussian: camera-space depth, 2D mean, conic, pixel radius and tile rectangle.

    Culled Gaussians get radius 0 and an empty rectangle.
    """
    n = means.shape[0]
    tiles_x = (width + TILE - 1) // TILE
    tiles_y = (height + TILE - 1) // TILE
    lim_xn, lim_xp, lim_yn, lim_yp = _fov_limits(width, height, fx, fy, cx, cy)
    w = _rotation(viewmat)
    for i in prange(n):
        radii[i] = 0
        rects[i, 0] = 0
        rects[i, 1] = 0
        rects[i, 2] = 0
        rects[i, 3] = 0
        mx = means[i, 0]
        my = means[i, 1]
        mz = means[i, 2]
        x, y, z = _to_camera(w, viewmat, mx, my, mz)
        depths[i] = z
        if z < near:
            continue
        qw = quats[i, 0]
        qx = quats[i, 1]
        qy = quats[i, 2]
        qz = quats[i, 3]
        qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if qn == 0.0:
            continue
        qn = 1.0 / qn
        r = _quat_to_rot(qw * qn, qx * qn, qy * qn, qz * qn)
        sx = scales[i, 0]
        sy = scales[i, 1]
        sz = scales[i, 2]
        m = _rot_scale(r, sx, sy, sz)
        sc = _cov_camera(w, m)
        j00, j02, j11, j12, _, _ = _jacobian(x, y, z, fx, fy, lim_xn, lim_xp, lim_yn, lim_yp, ortho)
        a, b, c = _cov2d(j00, j02, j11, j12, sc)
        det = a * c - b * b
        if det <= 0.0:
            continue
        if ortho:
            u = fx * x + cx
            v = fy * y + cy
        else:
            u = fx * x / z + cx
            v = fy * y / z + cy
        mid = 0.5 * (a + c)
        lam = mid + math.sqrt(max(0.1, mid * mid - det))
        rad = math.ceil(3.0 * math.sqrt(lam))
        if u + rad <= 0 or u - rad >= width or v + rad <= 0 or v - rad >= height:
            continue
        tx0 = min(max(0, int(math.floor((u - rad) / TILE))), tiles_x)
        tx1 = min(max(0, int(math.ceil((u + rad) / TILE))), tiles_x)
        ty0 = min(max(0, int(math.floor((v - rad) / TILE))), tiles_y)
        ty1 = min(max(0, int(math.ceil((v + rad) / TILE))), tiles_y)
        if tx1 <= tx0 or ty1 <= ty0:
            continue
        idet = 1.0 / det
        means2d[i, 0] = u
        means2d[i, 1] = v
        conics[i, 0] = c * idet
        conics[i, 1] = -b * idet
        conics[i, 2] = a * idet
        radii[i] = int(rad)
        rects[i, 0] = tx0
        rects[i, 1] = ty0
        rects[i, 2] = tx1
        rects[i, 3] = ty1


@njit(cache=True)
def _depth_order(depths, radii):
    """Indices of the visible Gaussians (radius > 0) by increasing depth, ties by index.

    LSD radix sort of the float bits (visible depths are > 0, where the bit pattern orders like
    the value): stable like a merge sort, ~5x faster than ``np.argsort`` at 50k Gaussians.
    """
    n = depths.shape[0]
    keys = depths.view(np.uint32)
    idx = np.empty(n, np.int32)
    m = 0
    for i in range(n):
        if radii[i] > 0:
            idx[m] = i
            m += 1
    idx = idx[:m]
    tmp = np.empty(m, np.int32)
    cnt = np.empty(257, np.int64)
    for shift in range(0, 32, 8):
        cnt[:] = 0
        for i in range(m):
            cnt[((keys[idx[i]] >> shift) & 255) + 1] += 1
        if cnt[1:].max() == m:  # every key shares this byte: the pass would not reorder
            continue
        for b in range(256):
            cnt[b + 1] += cnt[b]
        for i in range(m):
            b = (keys[idx[i]] >> shift) & 255
            tmp[cnt[b]] = idx[i]
            cnt[b] += 1
        idx, tmp = tmp, idx
    return idx


@njit(cache=True)
def bin_tiles(rects, depths, radii, n_tiles, tiles_x):
    """Counting sort of (tile, Gaussian) pairs by tile; depth order (stable) within each tile.

    Returns ``offsets[n_tiles + 1]`` and ``ids[n_isect]``: tile t owns ids[offsets[t]:offsets[t+1]].
    """
    n = rects.shape[0]
    counts = np.zeros(n_tiles + 1, np.int64)
    for i in range(n):
        if radii[i] > 0:
            for ty in range(rects[i, 1], rects[i, 3]):
                for tx in range(rects[i, 0], rects[i, 2]):
                    counts[ty * tiles_x + tx + 1] += 1
    offsets = np.cumsum(counts)
    ids = np.empty(offsets[n_tiles], np.int32)
    cursor = offsets[:n_tiles].copy()
    order = _depth_order(depths, radii)
    for k in range(order.shape[0]):
        i = order[k]
        for ty in range(rects[i, 1], rects[i, 3]):
            for tx in range(rects[i, 0], rects[i, 2]):
                t = ty * tiles_x + tx
                ids[cursor[t]] = i
                cursor[t] += 1
    return offsets, ids


@njit(inline="always", fastmath=_FM)
def _splat2d(means2d, conics, opacities, g):
    """Gaussian g on screen: centre, conic (A, B, C) and opacity."""
    return (means2d[g, 0], means2d[g, 1], conics[g, 0], conics[g, 1], conics[g, 2],
            opacities[g])


@njit(inline="always", fastmath=_FM)
def _footprint(mx, my, ca, cb, cc, op, x0, y0, x1, y1):
    """Pixel window [px0, px1) x [py0, py1) outside of which alpha < ALPHA_MIN for sure."""
    if op < ALPHA_MIN:
        return 0, 0, 0, 0
    smax = math.log(op / ALPHA_MIN)
    det = ca * cc - cb * cb
    # Half-extent of {0.5 d^T conic d <= smax} is sqrt(2 smax cov_xx); +1 px guards rounding.
    ex = math.sqrt(2.0 * smax * cc / det) + 1.0
    ey = math.sqrt(2.0 * smax * ca / det) + 1.0
    px0 = max(x0, int(math.floor(mx - ex - 0.5)))
    px1 = min(x1, int(math.ceil(mx + ex - 0.5)) + 1)
    py0 = max(y0, int(math.floor(my - ey - 0.5)))
    py1 = min(y1, int(math.ceil(my + ey - 0.5)) + 1)
    return px0, px1, py0, py1


@intrinsic
def _bits_to_f32(typingctx, bits):
    """The float32 whose IEEE bits are the int32 ``bits`` (vectorises: a plain bitcast)."""

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())

    return types.float32(types.int32), codegen


@njit(inline="always", fastmath=_FM)
def _exp_neg(s):
    """exp(-s) for s >= 0, branch-free so pixel loops vectorise (no SVML here).

    exp(-s) = 2^n 2^x with n = round(-s log2 e), |x| <= 1/2: 2^x by a degree-6 polynomial
    (Estrin form: a short dependency chain, the lane loops are latency bound) and 2^n written
    into the exponent bits. Relative error < 4e-7 for s <= ln 255 (alpha >= 1/255), checked by
    tests/splat/test_kernels.py; s is clamped at 12 (e^-12 < 1e-5 of full alpha).
    """
    y = min(s, _EXP_CLAMP) * _NEG_LOG2E
    n = np.floor(y + _F05)
    x = y - n
    x2 = x * x
    p = (_P5 * x + _P4 * x2) + (x2 * x) * ((_P3 + _P2 * x) + x2 * (_P1 + _P0 * x))
    return (_F1 + p) * _bits_to_f32((np.int32(n) + np.int32(127)) << np.int32(23))


@njit(inline="always", fastmath=_FM)
def _sigma(mx, my, ca, cb, cc, pcx, pcy):
    dx = mx - pcx
    dy = my - pcy
    return _F05 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy, dx, dy


@njit(inline="always", fastmath=_FM)
def _composite(mx, my, ca, cb, cc, op, pcx, pcy, t_old):
    """One pixel's step of front-to-back compositing: (stored T, weight a T, ends, used).

    A pixel that would drop below T_EPS ends without compositing and stores -T (finished).
    """
    sigma, _, _ = _sigma(mx, my, ca, cb, cc, pcx, pcy)
    a = min(_AMAX, op * _exp_neg(max(sigma, _F0)))
    t_new = t_old * (_F1 - a)
    live = (sigma >= _F0) & (a >= _AMIN) & (t_old > _F0)
    term = live & (t_new < _TEPS)
    use = live & (t_new >= _TEPS)
    t_store = t_new if use else (-t_old if term else t_old)
    return t_store, a * t_old if use else _F0, term, use


@njit(inline="always", fastmath=_FM)
def _composite_at(tr, last, j, kk, mx, my, ca, cb, cc, op, pcx, pcy):
    """``_composite`` on pixel j of a tile buffer: stores its T and last index, returns
    (weight, ends, used)."""
    t_st, wv, term, use = _composite(mx, my, ca, cb, cc, op, pcx, pcy, tr[j])
    tr[j] = t_st
    last[j] = kk if use else last[j]
    return wv, term, use


@njit(parallel=True, fastmath=_FM, cache=True)
def raster_fwd(
    means2d, conics, opacities, colors, offsets, ids, width, height, out_color, out_t, out_last,
    row_used,
):  # fmt: skip
    """Front-to-back compositing, one tile per task, Gaussian-major inside the tile.

    Looping Gaussians outside and pixels inside lets each Gaussian touch only the tile rows of its
    footprint, each row a branch-free 16-lane loop that vectorises; the per-pixel order (and so
    the result) is that of the pixel-major loop of 3DGS. A finished pixel keeps -T (negative) so
    later Gaussians skip it, and fully finished rows are skipped.
    ``out_last[y, x]`` is 1 + the in-tile index of the last composited Gaussian (0: none).
    ``row_used[k]`` (uint16: one bit per row of a 16-row tile, zeroed by the caller) gets bit r
    set when pair k composited a pixel of tile row r: about half the footprint rows composite
    nothing, and the backward pass skips them instead of recomputing that.
    Tile buffers are flat and indexed with unsigned ints: no wraparound branches in the loops.
    """
    dch = colors.shape[1]
    # RGB accumulates inside the lane loop: a separate pass per channel cost 1.6x the time.
    # (Offsets are literals: a constant computed outside prange reaches the loop as a runtime
    # value and the loop stopped vectorising, 7x slower.)
    rgb = dch == 3
    tiles_x = (width + TILE - 1) // TILE
    n_tiles = offsets.shape[0] - 1
    for t in prange(n_tiles):
        x0 = (t % tiles_x) * TILE
        y0 = (t // tiles_x) * TILE
        x1 = min(x0 + TILE, width)
        y1 = min(y0 + TILE, height)
        tr = np.ones(TILE * TILE, np.float32)
        acc = np.zeros(dch * TILE * TILE, np.float32)
        last = np.zeros(TILE * TILE, np.int32)
        wrow = np.zeros(TILE, np.float32)
        row_open = np.zeros(TILE, np.int32)
        for ly in range(y1 - y0):
            row_open[ly] = x1 - x0
        # Pixels of a partial tile that lie outside the image start finished (-1).
        for j in range(TILE * TILE):
            if x0 + j % TILE >= x1:
                tr[j] = -1.0
        n_open = (x1 - x0) * (y1 - y0)
        start = offsets[t]
        for k in range(start, offsets[t + 1]):
            g = ids[k]
            mx, my, ca, cb, cc, op = _splat2d(means2d, conics, opacities, g)
            px0, px1, py0, py1 = _footprint(mx, my, ca, cb, cc, op, x0, y0, x1, y1)
            kk = np.int32(k - start + 1)
            if px1 <= px0:
                continue
            c0 = colors[g, 0] if rgb else _F0
            c1 = colors[g, 1] if rgb else _F0
            c2 = colors[g, 2] if rgb else _F0
            # Per row, the footprint ellipse's x-interval: rows of the bounding box where it
            # misses the tile (corners of tilted ellipses) are skipped, ~20% of the time.
            # The margins (0.05 in log alpha, 1/2 px) keep every pixel with alpha >= 1/255.
            smax_r = np.float32(math.log(op / ALPHA_MIN)) + np.float32(0.05)
            ia = _F1 / ca
            for py in range(py0, py1):
                if row_open[py - y0] == 0:
                    continue
                base = np.uint64((py - y0) * TILE)
                pcy = np.float32(py) + _F05
                dyr = my - pcy
                rem = smax_r - _F05 * (cc - cb * cb * ia) * dyr * dyr
                if rem < _F0:
                    continue
                xs = mx + cb * dyr * ia
                hw = np.float32(math.sqrt(np.float32(2.0) * rem * ia)) + _F05
                if xs + hw < np.float32(x0) or xs - hw > np.float32(x1):
                    continue
                # Boolean flags, not counters: an int64 counter halves the vector width.
                any_term = False
                any_use = False
                # Two copies of the lane loop: a branch on ``rgb`` inside it stops vectorisation.
                if rgb:
                    for lx in range(TILE):
                        j = base + np.uint64(lx)
                        wv, term, use = _composite_at(tr, last, j, kk, mx, my, ca, cb, cc, op,
                                                      np.float32(x0 + lx) + _F05, pcy)  # fmt: skip
                        any_term = any_term | term
                        any_use = any_use | use
                        acc[j] += wv * c0
                        acc[j + np.uint64(TILE * TILE)] += wv * c1
                        acc[j + np.uint64(2 * TILE * TILE)] += wv * c2
                else:
                    for lx in range(TILE):
                        wv, term, use = _composite_at(tr, last, base + np.uint64(lx), kk, mx, my,
                                                      ca, cb, cc, op, np.float32(x0 + lx) + _F05,
                                                      pcy)  # fmt: skip
                        any_term = any_term | term
                        any_use = any_use | use
                        wrow[lx] = wv
                if any_use:
                    row_used[k] |= np.uint16(1 << (py - y0))
                if any_term:
                    still = 0
                    for lx in range(TILE):
                        still += tr[base + np.uint64(lx)] > _F0
                    n_open -= row_open[py - y0] - still
                    row_open[py - y0] = still
                if any_use and not rgb:
                    for d in range(dch):
                        c = colors[g, d]
                        dbase = np.uint64(d * TILE * TILE) + base
                        for lx in range(TILE):
                            acc[dbase + np.uint64(lx)] += wrow[lx] * c
            if n_open == 0:
                break
        for py in range(y0, y1):
            for px in range(x0, x1):
                j = (py - y0) * TILE + px - x0
                out_t[py, px] = abs(tr[j])
                out_last[py, px] = last[j]
                for d in range(dch):
                    out_color[py, px, d] = acc[d * TILE * TILE + j]


@njit(parallel=True, fastmath=_FM, cache=True)
def raster_bwd(
    means2d, conics, opacities, colors, offsets, ids, width, height, final_t, last,
    row_used, g_color, g_alpha, g_isect,
):  # fmt: skip
    """Back-to-front replay of each pixel's composite (transmittance rebuilt by division).

    Writes the gradient of every (tile, Gaussian) pair into its own row of ``g_isect``
    [n_isect, 6 + D] = (d mean2d x, y, d conic A, B, C, d opacity, d colour...), so tiles never
    race; ``reduce_isect`` sums the rows per Gaussian. Only the rows ``raster_fwd`` marked in
    ``row_used`` are replayed (no other row composited anything). Each is done in three
    vectorisable passes: alpha and T, the colour channels, then the geometry gradients.
    """
    dch = colors.shape[1]
    tiles_x = (width + TILE - 1) // TILE
    n_tiles = offsets.shape[0] - 1
    npix = TILE * TILE
    for t in prange(n_tiles):
        start = offsets[t]
        end = offsets[t + 1]
        if end == start:
            continue
        x0 = (t % tiles_x) * TILE
        y0 = (t // tiles_x) * TILE
        x1 = min(x0 + TILE, width)
        y1 = min(y0 + TILE, height)
        tcur = np.ones(npix, np.float32)
        tfin = np.ones(npix, np.float32)
        nlast = np.zeros(npix, np.int32)
        rest = np.zeros(dch * npix, np.float32)
        gc = np.zeros(dch * npix, np.float32)
        ga = np.zeros(npix, np.float32)
        r_a = np.zeros(TILE, np.float32)
        r_w = np.zeros(TILE, np.float32)
        r_tk = np.zeros(TILE, np.float32)
        r_da = np.zeros(TILE, np.float32)
        r_g = np.zeros(TILE, np.float32)
        pcxs = np.empty(TILE, np.float32)
        for lx in range(TILE):
            pcxs[lx] = np.float32(x0 + lx) + _F05
        kmax = 0
        for py in range(y0, y1):
            for px in range(x0, x1):
                j = (py - y0) * TILE + px - x0
                tcur[j] = final_t[py, px]
                tfin[j] = final_t[py, px]
                nl = last[py, px]
                nlast[j] = nl
                kmax = max(kmax, nl)
                ga[j] = g_alpha[py, px]
                for d in range(dch):
                    gc[d * npix + j] = g_color[py, px, d]
        for kk in range(kmax - 1, -1, -1):
            k = start + kk
            kk32 = np.int32(kk)
            g = ids[k]
            mx, my, ca, cb, cc, op = _splat2d(means2d, conics, opacities, g)
            used = np.int32(row_used[k])
            px0, px1, py0, py1 = _footprint(mx, my, ca, cb, cc, op, x0, y0, x1, y1)
            if px1 <= px0 or used == 0:
                py1 = py0
            gmx = _F0
            gmy = _F0
            gca = _F0
            gcb = _F0
            gcc = _F0
            gop = _F0
            for d in range(dch):
                g_isect[k, 6 + d] = 0.0
            for py in range(py0, py1):
                if not (used >> (py - y0)) & 1:
                    continue
                base = np.uint64((py - y0) * TILE)
                pcy = np.float32(py) + _F05
                n_live = np.int32(0)
                for lx in range(TILE):
                    j = base + np.uint64(lx)
                    pcx = pcxs[lx]
                    sigma, _, _ = _sigma(mx, my, ca, cb, cc, pcx, pcy)
                    gauss = _exp_neg(max(sigma, _F0))
                    r_g[lx] = gauss
                    a = min(_AMAX, op * gauss)
                    live = (kk32 < nlast[j]) & (sigma >= _F0) & (a >= _AMIN)
                    n_live = np.int32(n_live + np.int32(live))
                    a = a if live else _F0
                    inv = _F1 / (_F1 - a)
                    t_k = tcur[j] * inv
                    r_a[lx] = a
                    r_tk[lx] = t_k
                    r_w[lx] = a * t_k
                    r_da[lx] = ga[j] * tfin[j] * inv if live else _F0
                    tcur[j] = t_k
                if n_live == 0:
                    continue
                for d in range(dch):
                    col = colors[g, d]
                    dbase = np.uint64(d * npix) + base
                    gcol = _F0
                    for lx in range(TILE):
                        j = dbase + np.uint64(lx)
                        gcd = gc[j]
                        rd = rest[j]
                        a = r_a[lx]
                        gcol += r_w[lx] * gcd
                        r_da[lx] += (col - rd) * gcd * r_tk[lx]
                        rest[j] = a * col + (_F1 - a) * rd
                    g_isect[k, 6 + d] += gcol
                for lx in range(TILE):
                    sigma, dx, dy = _sigma(mx, my, ca, cb, cc, pcxs[lx], pcy)
                    a = r_a[lx]
                    # a == ALPHA_MAX: clamped, no gradient to opacity or shape (a == 0: dead).
                    dl_da = r_da[lx] if (a > _F0) & (a < _AMAX) else _F0
                    gop += dl_da * r_g[lx]
                    dl_ds = -dl_da * a
                    gmx += dl_ds * (ca * dx + cb * dy)
                    gmy += dl_ds * (cb * dx + cc * dy)
                    gca += dl_ds * _F05 * dx * dx
                    gcb += dl_ds * dx * dy
                    gcc += dl_ds * _F05 * dy * dy
            g_isect[k, 0] = gmx
            g_isect[k, 1] = gmy
            g_isect[k, 2] = gca
            g_isect[k, 3] = gcb
            g_isect[k, 4] = gcc
            g_isect[k, 5] = gop
        # Rows past the deepest contributor of the tile got no contribution.
        for k in range(start + kmax, end):
            for j in range(g_isect.shape[1]):
                g_isect[k, j] = 0.0


@njit(cache=True)
def reduce_isect(ids, g_isect, out):
    """out[g] += every row of ``g_isect`` that belongs to Gaussian g (out: [N, 6 + D]).

    One interleaved row per Gaussian: each scattered add touches one cache line, not five.
    """
    m = g_isect.shape[1]
    for k in range(ids.shape[0]):
        g = ids[k]
        for j in range(m):
            out[g, j] += g_isect[k, j]


@njit(parallel=True, fastmath=_FM, cache=True)
def project_bwd(
    means, quats, scales, viewmat, fx, fy, cx, cy, width, height, ortho, radii,
    g_means2d, g_conics, g_means, g_quats, g_scales,
):  # fmt: skip
    """Chain d(mean2d, conic) to d(mean, quat, scale) for the Gaussians that were not culled."""
    n = means.shape[0]
    lim_xn, lim_xp, lim_yn, lim_yp = _fov_limits(width, height, fx, fy, cx, cy)
    w = _rotation(viewmat)
    for i in prange(n):
        for j in range(3):
            g_means[i, j] = 0.0
            g_scales[i, j] = 0.0
        for j in range(4):
            g_quats[i, j] = 0.0
        if radii[i] <= 0:
            continue
        mx = means[i, 0]
        my = means[i, 1]
        mz = means[i, 2]
        x, y, z = _to_camera(w, viewmat, mx, my, mz)
        qw0 = quats[i, 0]
        qx0 = quats[i, 1]
        qy0 = quats[i, 2]
        qz0 = quats[i, 3]
        qn = 1.0 / math.sqrt(qw0 * qw0 + qx0 * qx0 + qy0 * qy0 + qz0 * qz0)
        qw = qw0 * qn
        qx = qx0 * qn
        qy = qy0 * qn
        qz = qz0 * qn
        r = _quat_to_rot(qw, qx, qy, qz)
        sx = scales[i, 0]
        sy = scales[i, 1]
        sz = scales[i, 2]
        m = _rot_scale(r, sx, sy, sz)
        sc = _cov_camera(w, m)
        j00, j02, j11, j12, clx, cly = _jacobian(
            x, y, z, fx, fy, lim_xn, lim_xp, lim_yn, lim_yp, ortho
        )
        a, b, c = _cov2d(j00, j02, j11, j12, sc)
        idet = 1.0 / (a * c - b * b)
        ia = c * idet
        ib = -b * idet
        ic = a * idet
        # conic = inv(cov): dL/dcov = -conic G conic, G the full-matrix gradient of the conic.
        ga = g_conics[i, 0]
        gb = 0.5 * g_conics[i, 1]
        gc = g_conics[i, 2]
        x00 = ia * ga + ib * gb
        x01 = ia * gb + ib * gc
        x10 = ib * ga + ic * gb
        x11 = ib * gb + ic * gc
        h00 = -(x00 * ia + x01 * ib)
        h01 = -0.5 * ((x00 * ib + x01 * ic) + (x10 * ia + x11 * ib))
        h11 = -(x10 * ib + x11 * ic)
        # cov = J Sc J^T: dSc = J^T H J, dJ = 2 H J Sc (rows 0 and 1 of J, columns 0..2).
        # J rows: r0 = (j00, 0, j02), r1 = (0, j11, j12).
        hj0 = (h00 * j00, h01 * j11, h00 * j02 + h01 * j12)
        hj1 = (h01 * j00, h11 * j11, h01 * j02 + h11 * j12)
        # J^T (H J): 3x3 with (J^T)[p, q] = J[q, p].
        jt = (j00, 0.0, 0.0, j11, j02, j12)  # rows p of J^T: (J[0,p], J[1,p])
        gsc = (
            jt[0] * hj0[0] + jt[1] * hj1[0], jt[0] * hj0[1] + jt[1] * hj1[1],
            jt[0] * hj0[2] + jt[1] * hj1[2],
            jt[2] * hj0[0] + jt[3] * hj1[0], jt[2] * hj0[1] + jt[3] * hj1[1],
            jt[2] * hj0[2] + jt[3] * hj1[2],
            jt[4] * hj0[0] + jt[5] * hj1[0], jt[4] * hj0[1] + jt[5] * hj1[1],
            jt[4] * hj0[2] + jt[5] * hj1[2],
        )  # fmt: skip
        gpx = 0.0
        gpy = 0.0
        gpz = 0.0
        gu = g_means2d[i, 0]
        gv = g_means2d[i, 1]
        if ortho:
            gpx = gu * fx
            gpy = gv * fy
        else:
            # (H J Sc) rows 0, 1; only dJ00, dJ02, dJ11, dJ12 matter.
            hjs00 = hj0[0] * sc[0] + hj0[1] * sc[3] + hj0[2] * sc[6]
            hjs02 = hj0[0] * sc[2] + hj0[1] * sc[5] + hj0[2] * sc[8]
            hjs11 = hj1[0] * sc[1] + hj1[1] * sc[4] + hj1[2] * sc[7]
            hjs12 = hj1[0] * sc[2] + hj1[1] * sc[5] + hj1[2] * sc[8]
            gj00 = 2.0 * hjs00
            gj02 = 2.0 * hjs02
            gj11 = 2.0 * hjs11
            gj12 = 2.0 * hjs12
            rz = 1.0 / z
            rz2 = rz * rz
            gpz += -(gj00 * fx + gj11 * fy) * rz2
            if clx:
                gpz += -j02 * rz * gj02  # j02 = -fx c / z
            else:
                gpx += -fx * rz2 * gj02
                gpz += 2.0 * fx * x * rz2 * rz * gj02
            if cly:
                gpz += -j12 * rz * gj12
            else:
                gpy += -fy * rz2 * gj12
                gpz += 2.0 * fy * y * rz2 * rz * gj12
            gpx += gu * fx * rz
            gpy += gv * fy * rz
            gpz += -(gu * fx * x + gv * fy * y) * rz2
        g_means[i, 0] = w[0] * gpx + w[3] * gpy + w[6] * gpz
        g_means[i, 1] = w[1] * gpx + w[4] * gpy + w[7] * gpz
        g_means[i, 2] = w[2] * gpx + w[5] * gpy + w[8] * gpz
        # Sc = W Sigma W^T -> dSigma = W^T dSc W; Sigma = M M^T -> dM = 2 dSigma M.
        gsig = _mm(_mm(_t(w), gsc), w)
        gm = _mm(gsig, m)
        g_scales[i, 0] = 2.0 * (gm[0] * r[0] + gm[3] * r[3] + gm[6] * r[6])
        g_scales[i, 1] = 2.0 * (gm[1] * r[1] + gm[4] * r[4] + gm[7] * r[7])
        g_scales[i, 2] = 2.0 * (gm[2] * r[2] + gm[5] * r[5] + gm[8] * r[8])
        gr = (
            2.0 * gm[0] * sx, 2.0 * gm[1] * sy, 2.0 * gm[2] * sz,
            2.0 * gm[3] * sx, 2.0 * gm[4] * sy, 2.0 * gm[5] * sz,
            2.0 * gm[6] * sx, 2.0 * gm[7] * sy, 2.0 * gm[8] * sz,
        )  # fmt: skip
        dw = 2.0 * (qx * (gr[7] - gr[5]) + qy * (gr[2] - gr[6]) + qz * (gr[3] - gr[1]))
        dx = 2.0 * (qy * (gr[1] + gr[3]) + qz * (gr[2] + gr[6]) + qw * (gr[7] - gr[5])) - 4.0 * qx * (
            gr[4] + gr[8]
        )
        dy = 2.0 * (qx * (gr[1] + gr[3]) + qw * (gr[2] - gr[6]) + qz * (gr[5] + gr[7])) - 4.0 * qy * (
            gr[0] + gr[8]
        )
        dz = 2.0 * (qw * (gr[3] - gr[1]) + qx * (gr[2] + gr[6]) + qy * (gr[5] + gr[7])) - 4.0 * qz * (
            gr[0] + gr[4]
        )
        # Through the normalisation q / |q|.
        dot = qw * dw + qx * dx + qy * dy + qz * dz
        g_quats[i, 0] = (dw - qw * dot) * qn
        g_quats[i, 1] = (dx - qx * dot) * qn
        g_quats[i, 2] = (dy - qy * dot) * qn
        g_quats[i, 3] = (dz - qz * dot) * qn
