"""Splats trained on downscaled working images: the intrinsics follow the pixels."""

from __future__ import annotations

import numpy as np

from worker.localize.reconstruction import training_image


def test_downscaled_image_keeps_projections_on_the_same_content() -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (384, 512, 3), dtype=np.uint8)
    K = np.array([[400.0, 0.0, 256.0], [0.0, 400.0, 192.0], [0.0, 0.0, 1.0]])
    small, K2 = training_image(rgb, K, 256)
    assert small.shape == (192, 256, 3)
    # A point's projection lands at the same fraction of the image (pixel edges scale).
    X = np.array([3.0, -1.5, 10.0])
    u = (K @ X)[:2] / X[2]
    u2 = (K2 @ X)[:2] / X[2]
    assert np.allclose(u2 / [256, 192], u / [512, 384])
    # The downscaled pixel is the mean of the 2x2 block it covers (INTER_AREA).
    assert abs(float(small[10, 20, 0]) - rgb[20:22, 40:42, 0].mean()) <= 1.0


def test_small_images_and_size_zero_are_left_alone() -> None:
    rgb = np.zeros((200, 100, 3), np.uint8)
    K = np.eye(3)
    for side in (0, 200, 256):
        out, K2 = training_image(rgb, K, side)
        assert out is rgb and K2 is K
