"""numba kernels of the ground mosaic (``worker.ground_mosaic``): the per-view resolution and
weights, and their accumulation, in one pass each instead of a dozen numpy passes over
float64 images (~140 ms of a 384 px mosaic of 24 views went there, bench/profile_query.py).

The arithmetic is numpy's, operation for operation and in its order (no fastmath: no FMA
contraction, no reassociation), so the mosaic is the same to the bit
(tests/test_ground_mosaic.py keeps the numpy version as the reference).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from worker.numba_cache import ensure_cache_dir

ensure_cache_dir(__file__)  # before the cache=True kernels below


@njit(cache=True)
def view_resolution(coeffs, footprint, ground_px, res, wgt):  # pragma: no cover - compiled
    """One view's image pixels per ground unit at the mosaic pixels it covers.

    ``coeffs``: the depth row of the view's camera-from-pixel map (3), the plane's x and y rows
    (3 + 3), the camera centre in the scene frame (3) and focal x centre height (1).
    ``footprint`` [S, S] is nonzero where the view's image lands. Writes the resolution of each
    covered pixel in front of the camera into ``res`` (row-major order; returns how many) and
    ``wgt`` [S, S] the weight before the sharpness power: the resolution times ``ground_px``
    clipped to [1e-3, 1e3], 0 elsewhere."""
    c20, c21, c22 = coeffs[0], coeffs[1], coeffs[2]
    p00, p01, p02 = coeffs[3], coeffs[4], coeffs[5]
    p10, p11, p12 = coeffs[6], coeffs[7], coeffs[8]
    cx, cy, cz, fz = coeffs[9], coeffs[10], coeffs[11], coeffs[12]
    czz = cz * cz
    n = 0
    rows, cols = footprint.shape
    for r in range(rows):
        j = np.float64(r)
        for c in range(cols):
            i = np.float64(c)
            w = 0.0
            z = c20 * i + c21 * j + c22
            if z > 1e-9 and footprint[r, c] != 0:
                x = p00 * i + p01 * j + p02 - cx
                y = p10 * i + p11 * j + p12 - cy
                rv = fz / (z * math.sqrt(x * x + y * y + czz))
                if rv > 0:
                    res[n] = rv
                    n += 1
                    w = min(max(rv * ground_px, 1e-3), 1e3)
            wgt[r, c] = np.float32(w)
    return n


@njit(cache=True)
def accumulate(colour, wgt, acc, wsum):  # pragma: no cover - compiled
    """acc += colour * wgt (per channel, float32), wsum += wgt, where the weight is nonzero
    (elsewhere both would add zero)."""
    rows, cols = wgt.shape
    for r in range(rows):
        for c in range(cols):
            w = wgt[r, c]
            if w != 0:
                for k in range(colour.shape[2]):
                    acc[r, c, k] += np.float32(colour[r, c, k]) * w
                wsum[r, c] += w
