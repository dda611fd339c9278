from __future__ import annotations

import math

import cv2
import numpy as np

from worker.localize.matching_verification import (
    MatchingConfig,
    extract_local_features,
    match_features,
)


def _texture(seed: int, size: int = 600) -> np.ndarray:
    """Multi-scale blobs and lines: enough structure for SIFT at several scales."""
    rng = np.random.default_rng(seed)
    img = np.zeros((size, size, 3), np.uint8)
    for _ in range(250):
        c = tuple(int(v) for v in rng.integers(0, size, 2))
        colour = tuple(int(v) for v in rng.integers(0, 256, 3))
        if rng.random() < 0.5:
            cv2.circle(img, c, int(rng.integers(3, 30)), colour, -1)
        else:
            d = tuple(int(v) for v in rng.integers(0, size, 2))
            cv2.line(img, c, d, colour, int(rng.integers(1, 6)))
    return cv2.GaussianBlur(img, (3, 3), 0)


def test_recovers_a_known_similarity() -> None:
    world = _texture(0)
    angle, scale = 35.0, 0.8
    M = cv2.getRotationMatrix2D((300, 300), angle, scale)  # render -> tile
    tile = cv2.warpAffine(world, M, (600, 600))
    tile = np.clip(tile.astype(np.float32) * 0.7 + 30, 0, 255).astype(np.uint8)  # other lighting
    cfg = MatchingConfig()
    res = match_features(extract_local_features(world), extract_local_features(tile), cfg)
    assert res.accepted(cfg)
    assert res.inliers > 200
    assert abs(res.scale - scale) < 0.01
    # OpenCV's positive angle is counter-clockwise on screen, i.e. -angle in y-down pixel coords.
    assert abs(math.degrees(res.rotation_rad) + angle) < 0.5
    np.testing.assert_allclose(res.similarity, M, atol=1.5)
    assert res.rms_px < 2.0


def test_unrelated_tile_is_rejected() -> None:
    cfg = MatchingConfig()
    res = match_features(
        extract_local_features(_texture(1)), extract_local_features(_texture(2)), cfg
    )
    assert res.inliers < cfg.min_inliers
    assert not res.accepted(cfg)


def test_blank_images_have_no_match() -> None:
    blank = np.zeros((64, 64, 3), np.uint8)
    feats = extract_local_features(blank)
    assert feats.keypoints.shape == (0, 2)
    res = match_features(feats, extract_local_features(_texture(3)))
    assert res.inliers == 0 and res.similarity is None


def test_mask_excludes_empty_render_area() -> None:
    img = _texture(4)
    mask = np.zeros(img.shape[:2], np.uint8)
    mask[:, :300] = 1
    feats = extract_local_features(img, mask)
    assert len(feats.keypoints) > 0
    assert feats.keypoints[:, 0].max() < 305


def test_clahe_recovers_matches_across_a_flat_dark_exposure() -> None:
    # A dull, dark copy (as under another sun and season) against the original: equalising local
    # contrast before SIFT finds the structure the plain gray image hides.
    img = _texture(4, 384)
    dark = np.clip(img.astype(np.float32) * 0.18 + 8, 0, 255).astype(np.uint8)
    plain, eq = MatchingConfig(clahe=False), MatchingConfig(clahe=True)
    m_plain = match_features(extract_local_features(dark, None, plain),
                             extract_local_features(img, None, plain), plain)  # fmt: skip
    m_eq = match_features(extract_local_features(dark, None, eq),
                          extract_local_features(img, None, eq), eq)  # fmt: skip
    assert m_eq.inliers > 1.2 * m_plain.inliers, (m_eq.inliers, m_plain.inliers)


def _crop(world: np.ndarray, x0: int, side: int, out: int) -> tuple[np.ndarray, np.ndarray]:
    """A square view of ``world`` and its [2, 3] view px -> world px affine."""
    img = cv2.resize(world[x0:x0 + side, x0:x0 + side], (out, out), interpolation=cv2.INTER_AREA)
    s = side / out
    return img, np.array([[s, 0.0, x0], [0.0, s, x0]])


def test_pooled_views_add_up_on_one_alignment_and_count_a_tile_keypoint_once() -> None:
    from worker.localize.matching_verification import match_views_pooled

    world = _texture(3)
    cfg = MatchingConfig(min_inliers=8)
    tile = world[150:450, 150:450]  # tile px = world px - 150
    tf = extract_local_features(tile, None, cfg, tile=True)
    views = [_crop(world, 100, 400, 300), _crop(world, 160, 280, 300)]
    # as a camera's pixel -> plane map does, the plane's y axis points up (a reflection)
    flip = np.diag([1.0, -1.0])
    feats = [(extract_local_features(img, None, cfg), flip @ a) for img, a in views]
    pooled = match_views_pooled(feats, tf, cfg)
    singles = [match_features(f, tf, cfg).inliers for f, _ in feats]
    assert pooled.result.inliers >= max(singles)
    assert pooled.result.inliers <= sum(singles) + 5  # a tile keypoint counts once
    assert sum(pooled.per_view) == pooled.result.inliers
    # the similarity is the best view's render px -> tile px
    img, a = views[pooled.view]
    uv = np.array([[50.0, 60.0], [250.0, 200.0]])
    want = uv @ a[:, :2].T + a[:, 2] - 150
    got = uv @ pooled.result.similarity[:, :2].T + pooled.result.similarity[:, 2]
    assert np.abs(got - want).max() < 1.5
    # the same views against an unrelated tile stay far below
    other = extract_local_features(_texture(4)[150:450, 150:450], None, cfg, tile=True)
    assert match_views_pooled(feats, other, cfg).result.inliers < pooled.result.inliers / 5


def test_tile_blur_applies_to_tiles_only() -> None:
    img = _texture(5)[:300, :300]
    cfg = MatchingConfig(tile_blur=3.0)
    sharp = extract_local_features(img, None, cfg)
    blurred = extract_local_features(img, None, cfg, tile=True)
    assert len(blurred.keypoints) < 0.8 * len(sharp.keypoints)
    off = MatchingConfig(tile_blur=0.0)
    assert len(extract_local_features(img, None, off, tile=True).keypoints) == len(
        sharp.keypoints)


def test_guided_matching_recovers_what_the_ratio_test_drops_on_a_soft_render() -> None:
    # A soft, noisy render (CPU splats) of a sharp tile: many true pairs fail the ratio test
    # but sit among each other's nearest descriptors where the first similarity puts them.
    world = _texture(0)
    M = cv2.getRotationMatrix2D((300, 300), 20, 0.9)
    tile = extract_local_features(cv2.warpAffine(world, M, (600, 600)))
    soft = cv2.GaussianBlur(world, (0, 0), 3.0)
    soft = np.clip(soft + np.random.default_rng(1).normal(0, 6, soft.shape), 0, 255)
    render = extract_local_features(soft.astype(np.uint8))
    plain = MatchingConfig(min_inliers=8, ratio=0.95, mutual=True, guided_k=0, frame_check=False)
    guided = MatchingConfig(min_inliers=8, ratio=0.95, mutual=True, guided_k=5, frame_check=False)
    a, b = match_features(render, tile, plain), match_features(render, tile, guided)
    assert b.inliers >= 1.1 * a.inliers, (a.inliers, b.inliers)
    np.testing.assert_allclose(b.similarity, M, atol=1.5)
    # An unrelated tile gains no verification from it.
    other = extract_local_features(_texture(2))
    assert match_features(render, other, guided).inliers < guided.min_inliers


def test_frame_check_removes_random_inliers_and_keeps_true_ones() -> None:
    world = _texture(0)
    M = cv2.getRotationMatrix2D((300, 300), 20, 0.9)
    tile = extract_local_features(cv2.warpAffine(world, M, (600, 600)))
    render = extract_local_features(cv2.GaussianBlur(world, (0, 0), 3.0))
    plain = MatchingConfig(min_inliers=8, ratio=0.95, mutual=True, guided_k=0, frame_check=False)
    framed = MatchingConfig(min_inliers=8, ratio=0.95, mutual=True, guided_k=0, frame_check=True)
    a, b = match_features(render, tile, plain), match_features(render, tile, framed)
    assert b.inliers >= 0.95 * a.inliers and b.accepted(framed)
    others = [extract_local_features(_texture(s)) for s in (2, 3, 4, 5)]
    loose = [match_features(render, o, plain).inliers for o in others]
    strict = [match_features(render, o, framed).inliers for o in others]
    assert sum(strict) <= 0.3 * sum(loose) and max(strict) <= 2, (loose, strict)


def test_nearest_neighbours_from_one_product_equal_brute_force() -> None:
    # The kNN and the mutual check come from one descriptor product; they must be what
    # OpenCV's exact brute-force matcher finds both ways.
    from worker.localize.nearest import nearest_neighbours

    a = extract_local_features(cv2.GaussianBlur(_texture(0), (0, 0), 2.0))
    b = extract_local_features(_texture(0))
    knn = nearest_neighbours(a.descriptors, b.descriptors, 3)
    bf = cv2.BFMatcher(cv2.NORM_L2)
    ref = bf.knnMatch(a.descriptors, b.descriptors, k=3)
    same = np.array([[m.trainIdx for m in row] for row in ref]) == knn.index
    assert same[:, 0].mean() > 0.999 and same.mean() > 0.995  # ties aside
    np.testing.assert_allclose(knn.distance, [[m.distance for m in row] for row in ref],
                               atol=2e-3)  # fmt: skip
    back = np.array([m.trainIdx for m in bf.match(b.descriptors, a.descriptors)])
    assert (knn.back == back).mean() > 0.999


def _guided_reference(a, b, sim, k: int, config: MatchingConfig) -> tuple[np.ndarray, np.ndarray]:
    """Guided pairs by their definition: every render keypoint's k-th nearest tile descriptor
    from a full kNN at k (what the verification did before it kept two neighbours)."""
    from scipy.spatial import cKDTree

    from worker.localize.nearest import nearest_neighbours

    kth = nearest_neighbours(a.descriptors, b.descriptors, k).distance[:, k - 1]
    proj = a.keypoints.astype(np.float64) @ sim[:, :2].T + sim[:, 2]
    near = cKDTree(b.keypoints).query_ball_point(proj, config.ransac_px)
    q = np.repeat(np.arange(len(near)), [len(n) for n in near])
    t = np.concatenate([np.asarray(n, np.int64) for n in near])
    d = np.linalg.norm(a.descriptors[q] - b.descriptors[t], axis=1)
    ok = d <= kth[q] + 1e-6
    q, t, d = q[ok], t[ok], d[ok]
    order = np.argsort(d, kind="stable")
    q, t = q[order], t[order]
    _, first_q = np.unique(q, return_index=True)
    q, t = q[np.sort(first_q)], t[np.sort(first_q)]
    _, first_t = np.unique(t, return_index=True)
    return q[np.sort(first_t)], t[np.sort(first_t)]


def test_guided_pairs_are_those_of_a_full_k_nearest_search(monkeypatch) -> None:
    # The kNN keeps two neighbours and the k-th distance is found only where a tile keypoint
    # lies near a predicted place (first bounded on a few columns): the same pairs as before.
    from worker.localize import matching_verification as mv
    from worker.localize import nearest as nn

    world = _texture(0)
    M = cv2.getRotationMatrix2D((300, 300), 20, 0.9)
    tile = extract_local_features(cv2.warpAffine(world, M, (600, 600)))
    soft = cv2.GaussianBlur(world, (0, 0), 3.0)
    render = extract_local_features(soft)
    other = extract_local_features(_texture(2))
    for compiled in (nn._nearest, None):
        monkeypatch.setattr(nn, "_nearest", compiled)
        for k, b, sim in ((5, tile, M), (10, tile, M), (10, other, M), (40, tile, M)):
            config = MatchingConfig(ratio=0.95, guided_k=k)
            knn = nn.nearest_neighbours(render.descriptors, b.descriptors, 2, keep_similarity=True)
            np.testing.assert_array_equal(knn.similarity, render.descriptors @ b.descriptors.T)
            got = mv._guided_pairs(render, b, sim, knn, config)
            want = _guided_reference(render, b, sim, k, config)
            assert len(want[0]) > (20 if b is tile else -1)
            np.testing.assert_array_equal(got[0], want[0])
            np.testing.assert_array_equal(got[1], want[1])
