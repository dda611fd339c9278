"""The coarse overlap prediction that picks SfM's image pairs (worker/sfm_pairs.py)."""

from __future__ import annotations

import numpy as np
import pytest

from worker.localize import nearest
from worker.sfm_pairs import coarse_descriptors, coarse_match_counts, select_pairs


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def test_coarse_descriptors_keep_the_largest_scales_normalised() -> None:
    desc = np.arange(5 * 4, dtype=np.uint8).reshape(5, 4) + 1
    scales = np.array([1.0, 9.0, 3.0, 9.0, 0.5])
    out = coarse_descriptors(desc, scales, 3)
    assert out.dtype == np.float32 and out.shape == (3, 4)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, rtol=1e-6)
    # Scales 9, 9 (stable: index 1 before 3), then 3.
    np.testing.assert_allclose(out, _unit(desc[[1, 3, 2]].astype(np.float64)), rtol=1e-6)
    assert coarse_descriptors(desc, scales, 50).shape == (5, 4)
    with pytest.raises(ValueError, match="scales"):
        coarse_descriptors(desc, scales[:2], 3)


def _views(rng: np.random.Generator, n: int, per: int, shared: int) -> list[np.ndarray]:
    """Views along a line: view i shows landmarks i*step .. i*step+per-1, so neighbours share
    ``shared`` of them and far views none; each sighting is the landmark plus a little noise."""
    step = per - shared
    landmarks = rng.normal(size=(step * n + per, 64))
    return [_unit(landmarks[i * step: i * step + per] + 0.05 * rng.normal(size=(per, 64)))
            for i in range(n)]


def test_counts_follow_the_shared_landmarks(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(0)
    views = _views(rng, 6, 40, 20)
    counts = coarse_match_counts(views)
    assert counts.shape == (6, 6) and (counts == counts.T).all() and (np.diag(counts) == 0).all()
    for i in range(5):
        assert counts[i, i + 1] >= 15  # 20 shared landmarks, nearly all found
    far = [counts[i, j] for i in range(6) for j in range(i + 2, 6)]
    assert max(far) <= 2  # unrelated random vectors rarely pass mutual + ratio
    # An image with fewer features than the others, and one with none: view 2 cut to its
    # first 25 landmarks still shares 20 with view 1 but only 5 with view 3.
    views[2] = views[2][:25]
    views.append(np.zeros((0, 64), np.float32))
    counts = coarse_match_counts(views)
    assert counts[1, 2] >= 15 and 2 <= counts[2, 3] <= 5 and (counts[6] == 0).all()
    assert coarse_match_counts(views[:1]).shape == (1, 1)
    # The numpy fallback of the neighbour kernel counts the same.
    monkeypatch.setattr(nearest, "_nearest", None)
    np.testing.assert_array_equal(coarse_match_counts(views), counts)


def test_select_pairs_keeps_neighbours_and_a_connected_graph() -> None:
    rng = np.random.default_rng(1)
    n = 10
    counts = np.zeros((n, n), dtype=np.int64)
    # Two clusters of five, strongly matched inside, one weak link 4-5 between them.
    for block in (range(0, 5), range(5, 10)):
        for i in block:
            for j in block:
                if i != j:
                    counts[i, j] = 50 + rng.integers(0, 10)
    counts = np.maximum(counts, counts.T)
    counts[4, 5] = counts[5, 4] = 1
    pairs = select_pairs(counts, neighbors=2)
    assert all(a < b for a, b in pairs) and len(set(pairs)) == len(pairs)
    assert (4, 5) in pairs  # only the spanning tree brings the weak link
    for i in range(n):
        others = (j for j in range(n) if j != i)
        top2 = sorted(others, key=lambda j: (-counts[i, j], abs(i - j), j))[:2]
        assert all((min(i, j), max(i, j)) in pairs for j in top2)
    assert len(pairs) < n * (n - 1) // 2
    # A graph with no link at all between the clusters is still made connected.
    counts[4, 5] = counts[5, 4] = 0
    pairs = select_pairs(counts, neighbors=2)
    reached, frontier = {0}, [0]
    while frontier:
        i = frontier.pop()
        for a, b in pairs:
            for x, y in ((a, b), (b, a)):
                if x == i and y not in reached:
                    reached.add(y)
                    frontier.append(y)
    assert reached == set(range(n))
    assert select_pairs(counts, neighbors=20) == [(i, j) for i in range(n) for j in range(i + 1, n)]
    with pytest.raises(ValueError, match="neighbors"):
        select_pairs(counts, 0)
    with pytest.raises(ValueError, match="square"):
        select_pairs(counts[:3], 2)


def test_the_retry_after_predicted_pairs_matches_every_pair_it_would_otherwise() -> None:
    from worker.sfm import SfMConfig, choose_matcher

    assert choose_matcher(24, SfMConfig()) == "overlap"
    assert choose_matcher(41, SfMConfig()) == "sequential"
    ov = SfMConfig(matcher="overlap")
    assert choose_matcher(24, ov) == "overlap" and choose_matcher(200, ov) == "overlap"
    assert choose_matcher(24, ov, pruned=False) == "exhaustive"
    assert choose_matcher(200, ov, pruned=False) == "sequential"
    for m in ("exhaustive", "sequential"):
        assert choose_matcher(24, SfMConfig(matcher=m), pruned=False) == m


def test_keypoint_scales_of_every_colmap_layout() -> None:
    from worker.sfm_pairs import keypoint_scales

    affine = np.array([[5.0, 6.0, 2.0, 0.0, 0.0, 2.0], [1.0, 1.0, 0.0, -3.0, 3.0, 0.0]])
    np.testing.assert_allclose(keypoint_scales(affine), [2.0, 3.0])
    np.testing.assert_allclose(keypoint_scales(np.array([[1.0, 2.0, 4.5, 0.3]])), [4.5])
    np.testing.assert_allclose(keypoint_scales(np.zeros((3, 2))), [1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="rows"):
        keypoint_scales(np.zeros(4))
