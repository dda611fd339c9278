"""Match pictures: the inlier pairs drawn between a render and a tile."""

from __future__ import annotations

import cv2
import numpy as np

from worker.localize.match_picture import HEADER_PX, match_picture
from worker.localize.matching_verification import (
    MatchingConfig,
    extract_local_features,
    match_features,
)
from worker.synth import make_town, render_topdown


def _pair() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    town = make_town(3)
    tile = render_topdown(town, (0.0, 0.0), 240.0, 256)
    # The "render": the same ground turned by 20 degrees and shifted a little.
    render = render_topdown(town, (12.0, -8.0), 240.0, 256, yaw_deg=20.0)
    other = render_topdown(town, (900.0, 900.0), 240.0, 256)
    return render, tile, other


def test_picture_shows_the_inliers_of_a_true_match() -> None:
    render, tile, other = _pair()
    cfg = MatchingConfig(min_inliers=15)
    picture, pairs = match_picture(render, tile, None, cfg, "T1 #1 tile")
    assert picture.dtype == np.uint8
    assert picture.shape == (HEADER_PX + 256, 256 + 8 + 256, 3)
    assert pairs.inliers >= 15 and pairs.similarity is not None
    # Same thresholds as matching verification: its count is of the same size.
    ref = match_features(extract_local_features(render, None, cfg),
                         extract_local_features(tile, None, cfg, tile=True), cfg)
    assert abs(pairs.inliers - ref.inliers) <= max(5, ref.inliers // 5)
    # The inlier pairs agree with the similarity: render points map onto tile points.
    proj = pairs.render_pts @ pairs.similarity[:, :2].T + pairs.similarity[:, 2]
    assert np.median(np.linalg.norm(proj - pairs.tile_pts, axis=1)) < cfg.ransac_px
    # Lines are drawn (green) across the gap between the two images.
    gap = picture[HEADER_PX:, 256:264]
    assert (gap[..., 1] > 150).any() and (gap[..., 0] < 120).any()
    # A wrong tile gives fewer inliers than the true one.
    _, wrong = match_picture(render, other, None, cfg)
    assert wrong.inliers < pairs.inliers


def test_tile_of_another_size_is_resized_and_gray_is_accepted() -> None:
    render, tile, _ = _pair()
    big = cv2.resize(tile, (512, 512))
    picture, pairs = match_picture(cv2.cvtColor(render, cv2.COLOR_RGB2GRAY), big,
                                   np.ones(render.shape[:2], bool))
    assert picture.shape == (HEADER_PX + 256, 520, 3)
    assert pairs.inliers > 0
