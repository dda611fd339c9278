"""The compiled one-pass nearest neighbours (worker/localize/_nearest.cpp) give exactly what
numpy's argmax passes give, ties included, and refuse bad arrays with a reason."""

from __future__ import annotations

import os

import numpy as np
import pytest

from worker.localize import matching_verification as mv


@pytest.fixture(scope="module")
def nearest():
    if mv._nearest is None:
        if os.environ.get("CI"):
            pytest.fail("worker.localize._nearest was not built (make install compiles it)")
        pytest.skip("worker.localize._nearest not built")
    return mv._nearest


def _features(n: int, seed: int, dup: int = 0) -> mv.LocalFeatures:
    rng = np.random.default_rng(seed)
    d = rng.random((n, 128)).astype(np.float32)
    if dup:  # repeated descriptors: equal similarities, ties in both directions
        d[-dup:] = d[:dup]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    z = np.zeros(n, np.float32)
    return mv.LocalFeatures(rng.random((n, 2)).astype(np.float32) * 384, d, z, z + 4)


@pytest.mark.parametrize(("n", "m", "k"), [(700, 650, 10), (37, 1203, 2), (9, 5, 5),
                                           (300, 13, 10), (4, 4, 2)])
@pytest.mark.parametrize("dup", [0, 3])
def test_compiled_neighbours_equal_numpys(monkeypatch, nearest, n, m, k, dup):
    a, b = _features(n, 1, dup), _features(m, 2, min(dup, m - 1))
    if dup:  # the same descriptors on both sides too
        b.descriptors[:dup] = a.descriptors[:dup]
    got = mv._knn(a, b, k)
    monkeypatch.setattr(mv, "_nearest", None)
    want = mv._knn(a, b, k)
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
