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
    # [N, M] the product they came from, when asked for (kth_distance), else None
    similarity: np.ndarray | None = None


def nearest_neighbours(a: np.ndarray, b: np.ndarray, k: int,
                       keep_similarity: bool = False) -> Neighbours:
    """Exact nearest neighbours both ways between unit-norm descriptors ``a`` [N, D] (render)
    and ``b`` [M, D] (tile) from one product: the distance is sqrt(2 - 2 a.b), so the nearest
    is the largest dot product (one BLAS product instead of two brute-force passes,
    bench/profile_query.py). Fewer than 3 on either side: no neighbours. ``keep_similarity``:
    the product comes back too, for a later ``kth_distance``."""
    n, m = len(a), len(b)
    if n < 3 or m < 3:
        return Neighbours(np.zeros((n, 0), np.int64), np.zeros((n, 0), np.float32),
                          np.zeros(m, np.int64))
    sim = np.ascontiguousarray(a @ b.T, np.float32)
    kept = sim if keep_similarity else None
    k = min(k, m)
    if _nearest is not None and k <= NEAREST_MAX_K:
        # One pass for the rows' top k and the columns' argmax (the passes below cost about as
        # much as the product; bench/matching_speed.py), the same answer.
        index, best, back = _top_k(sim, k)
        return Neighbours(index, _distance(best), back, kept)
    if keep_similarity:  # the passes below overwrite what they take
        sim = sim.copy()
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
    return Neighbours(index, _distance(best), back, kept)


def kth_distance(sim: np.ndarray, rows: np.ndarray, k: int,
                 columns: int | None = None) -> np.ndarray:
    """Distance to the k-th nearest tile descriptor (1 <= k <= M) of each of ``rows``: what
    ``nearest_neighbours(.., k).distance[rows, k - 1]`` gives, from the same product. With
    ``columns`` (>= k), among the first that many tile descriptors only: an upper bound.

    Guided matching needs it only for the render keypoints near a predicted tile keypoint,
    so the full kNN can keep two neighbours (product and kernel 7.4 ms at k = 10 against 4.2 ms
    at k = 2 for 1398 x 1343 keypoints, bench/matching_speed.py)."""
    sub = np.ascontiguousarray(sim[rows] if columns is None else sim[rows, :columns], np.float32)
    if not len(sub):
        return np.zeros(0, np.float32)
    if _nearest is not None and k <= NEAREST_MAX_K:
        best = _top_k(sub, k)[1][:, k - 1]
    else:  # the k-th largest value is the same whichever way it is found
        best = np.partition(sub, sub.shape[1] - k, axis=1)[:, sub.shape[1] - k]
    return _distance(best)


def _top_k(sim: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The kernel's rows' top k (columns, values) and columns' argmax."""
    n, m = sim.shape
    index = np.empty((n, k), np.int64)
    best = np.empty((n, k), np.float32)
    cols = np.empty(m, np.int64)
    _nearest.nearest(sim, n, m, k, index, best, cols)
    return index, best, cols


def _distance(best: np.ndarray) -> np.ndarray:
    return np.sqrt(np.maximum(2.0 - 2.0 * best, 0.0)).astype(np.float32)


def column_argmax(sim: np.ndarray) -> np.ndarray:
    """``sim.argmax(axis=0)``, exact, from a vectorised column maximum and one row scan."""
    rows, cols = np.divmod(np.flatnonzero(sim == sim.max(axis=0)), sim.shape[1])
    back = np.zeros(sim.shape[1], np.int64)  # row-major order: rows ascending
    back[cols[::-1]] = rows[::-1]  # the last write wins: a tie keeps its first row
    return back
