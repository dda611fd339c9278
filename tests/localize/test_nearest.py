"""The compiled one-pass nearest neighbours (worker/localize/_nearest.cpp) give exactly what
numpy's argmax passes give, ties included, and refuse bad arrays with a reason."""

from __future__ import annotations

import os

import numpy as np
import pytest

from worker.localize import nearest as nn


@pytest.fixture(scope="module")
def nearest():
    if nn._nearest is None:
        if os.environ.get("CI"):
            pytest.fail("worker.localize._nearest was not built (make install compiles it)")
        pytest.skip("worker.localize._nearest not built")
    return nn._nearest


def _descriptors(n: int, seed: int, dup: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.random((n, 128)).astype(np.float32)
    if dup:  # repeated descriptors: equal similarities, ties in both directions
        d[-dup:] = d[:dup]
    return d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.mark.parametrize(("n", "m", "k"), [(700, 650, 10), (37, 1203, 2), (9, 5, 5),
                                           (300, 13, 10), (4, 4, 2)])
@pytest.mark.parametrize("dup", [0, 3])
def test_compiled_neighbours_equal_numpys(monkeypatch, nearest, n, m, k, dup):
    a, b = _descriptors(n, 1, dup), _descriptors(m, 2, min(dup, m - 1))
    if dup:  # the same descriptors on both sides too
        b[:dup] = a[:dup]
    got = nn.nearest_neighbours(a, b, k)
    monkeypatch.setattr(nn, "_nearest", None)
    want = nn.nearest_neighbours(a, b, k)
    np.testing.assert_array_equal(got.index, want.index)
    np.testing.assert_array_equal(got.distance, want.distance)
    np.testing.assert_array_equal(got.back, want.back)


def test_exact_ties_keep_the_lower_index(nearest):
    sim = np.array([[0.5, 0.9, 0.9, 0.1, 0.9, 0.2, 0.3, 0.9, 0.9, 0.4],
                    [0.9, 0.9, 0.1, 0.1, 0.9, 0.2, 0.3, 0.9, 0.9, 0.4]], np.float32)
    index, best, back = np.empty((2, 4), np.int64), np.empty((2, 4), np.float32), np.empty(10,
                                                                                         np.int64)
    nearest.nearest(sim, 2, 10, 4, index, best, back)
    assert index.tolist() == [[1, 2, 4, 7], [0, 1, 4, 7]]
    assert back.tolist() == sim.argmax(axis=0).tolist()


def test_bad_arrays_are_refused(nearest):
    sim = np.zeros((3, 4), np.float32)
    index, best, back = np.empty((3, 2), np.int64), np.empty((3, 2), np.float32), np.empty(4,
                                                                                         np.int64)
    with pytest.raises(ValueError, match="k <="):
        nearest.nearest(sim, 3, 4, 5, index, best, back)
    with pytest.raises(TypeError, match="sim"):
        nearest.nearest(sim.astype(np.float64), 3, 4, 2, index, best, back)
    with pytest.raises(ValueError, match="back"):
        nearest.nearest(sim, 3, 4, 2, index, best, np.empty(3, np.int64))
    with pytest.raises(TypeError, match="index"):
        nearest.nearest(sim, 3, 4, 2, index.astype(np.int32), best, back)


@pytest.mark.parametrize("k", [2, 7, 10])
def test_kth_distance_is_the_kth_neighbours(monkeypatch, nearest, k):
    a, b = _descriptors(400, 3, 3), _descriptors(900, 4, 3)
    b[:3] = a[:3]  # ties
    rows = np.arange(0, 400, 3)
    for compiled in (nearest, None):
        monkeypatch.setattr(nn, "_nearest", compiled)
        full = nn.nearest_neighbours(a, b, k)
        two = nn.nearest_neighbours(a, b, 2, keep_similarity=True)
        np.testing.assert_array_equal(two.similarity, a @ b.T)  # not overwritten by the passes
        np.testing.assert_array_equal(two.distance, full.distance[:, :2])
        got = nn.kth_distance(two.similarity, rows, k)
        np.testing.assert_array_equal(got, full.distance[rows, k - 1])
        bound = nn.kth_distance(two.similarity, rows, k, columns=64)
        assert (bound >= got).all() and (bound > got).any()
        assert nn.kth_distance(two.similarity, rows[:0], k).shape == (0,)
