"""Nearest descriptors both ways for matching verification (render keypoints against a tile's),
the step that costs most of a candidate's verification after the BLAS product.

The one-pass kernel (``_nearest.cpp``, an optional extension that ``pip install`` compiles)
gives each row's k largest similarities and each column's largest in one read of the matrix;
without it, numpy's k argmax passes and a column maximum give the same answer bit for bit
(tests/localize/test_nearest.py). ``_nearest`` is None where the extension was not built.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

try:
    from worker.localize import _nearest
except ImportError:
    _nearest = None
NEAREST_MAX_K = 64  # _nearest.cpp's limit


@dataclass(frozen=True)
class Neighbours:
    """Render -> tile nearest descriptors, and each tile keypoint's nearest render keypoint."""

    index: np.ndarray  # [N, k] tile keypoints, nearest first
    distance: np.ndarray  # [N, k] their L2 descriptor distances
    back: np.ndarray  # [M] nearest render keypoint of each tile keypoint


def nearest_neighbours(a: np.ndarray, b: np.ndarray, k: int) -> Neighbours:
    """Exact nearest neighbours both ways between unit-norm descriptors ``a`` [N, D] (render)
    and ``b`` [M, D] (tile) from one product: the distance is sqrt(2 - 2 a.b), so the nearest
    is the largest dot product (one BLAS product instead of two brute-force passes,
    bench/profile_query.py). Fewer than 3 on either side: no neighbours."""
    n, m = len(a), len(b)
    if n < 3 or m < 3:
        return Neighbours(np.zeros((n, 0), np.int64), np.zeros((n, 0), np.float32),
                          np.zeros(m, np.int64))
    sim = a @ b.T
    k = min(k, m)
    if _nearest is not None and k <= NEAREST_MAX_K:
        # One pass for the rows' top k and the columns' argmax (the passes below cost about as
        # much as the product; bench/matching_speed.py), the same answer.
        index = np.empty((n, k), np.int64)
        best = np.empty((n, k), np.float32)
        back = np.empty(m, np.int64)
        _nearest.nearest(np.ascontiguousarray(sim, np.float32), n, m, k, index, best, back)
        distance = np.sqrt(np.maximum(2.0 - 2.0 * best, 0.0)).astype(np.float32)
        return Neighbours(index, distance, back)
    # Each tile keypoint's nearest render keypoint from the column maxima: numpy's argmax over
    # axis 0 of a row-major matrix is a strided scan (88 ms at 2500 x 4000 against 5 ms for
    # the maxima, bench/matching_speed.py); the row attaining it is found only where asked.
    back = column_argmax(sim)
    rows = np.arange(n)
    index = np.empty((n, k), np.int64)
    best = np.empty((n, k), np.float32)
    for j in range(k):  # k is 2-10: k argmax passes beat a partition of the whole matrix
        col = sim.argmax(axis=1)
        index[:, j], best[:, j] = col, sim[rows, col]
        sim[rows, col] = -np.inf
    distance = np.sqrt(np.maximum(2.0 - 2.0 * best, 0.0)).astype(np.float32)
    return Neighbours(index, distance, back)


def column_argmax(sim: np.ndarray) -> np.ndarray:
    """``sim.argmax(axis=0)``, exact, from a vectorised column maximum and one row scan."""
    rows, cols = np.divmod(np.flatnonzero(sim == sim.max(axis=0)), sim.shape[1])
    back = np.zeros(sim.shape[1], np.int64)  # row-major order: rows ascending
    back[cols[::-1]] = rows[::-1]  # the last write wins: a tie keeps its first row
    return back
