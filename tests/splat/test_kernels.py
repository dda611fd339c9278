"""The compiled rasterizer's inline helpers against numpy, where the kernels depend on their accuracy."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from worker.splat._jit import kernels


def test_exp_neg_is_accurate_wherever_alpha_counts():
    exp_neg = kernels()._exp_neg

    @njit(fastmath=True)
    def many(s, out):
        for i in range(s.shape[0]):
            out[i] = exp_neg(s[i])

    s = np.linspace(0.0, 14.0, 200_001).astype(np.float32)
    out = np.empty_like(s)
    many(s, out)
    want = np.exp(-s.astype(np.float64))
    rel = np.abs(out - want) / want
    counts = s <= math.log(255.0)  # alpha = opacity * exp(-s) >= 1/255 is possible
    assert rel[counts].max() < 4e-7
    # Beyond ln 255 the value only decides a skip: it stays positive, below 1/255, and is
    # clamped at exp(-12) past 12.
    tail = ~counts
    assert np.all(out[tail] > 0) and np.all(out[tail] < 1.0 / 255.0)
    np.testing.assert_allclose(out[s >= 12.0], math.exp(-12.0), rtol=1e-6)


def test_reduce_isect_sums_each_gaussians_rows_in_their_order():
    rng = np.random.default_rng(5)
    n, rows = 3001, 40_000
    ids = rng.integers(0, n, rows).astype(np.int32)  # rows come tile by tile, not by Gaussian
    g_isect = (rng.standard_normal((rows, 9)) * 10.0 ** rng.integers(-4, 4, (rows, 1)))
    g_isect = g_isect.astype(np.float32)
    want = np.zeros((n, 9), np.float32)
    for k in range(rows):  # the serial order, in float32 like the kernel
        want[ids[k]] += g_isect[k]
    got = np.zeros((n, 9), np.float32)
    kernels().reduce_isect(ids, g_isect, got)
    assert np.array_equal(got, want)
