from __future__ import annotations

import math

import numpy as np
import pytest

from worker.localize.candidate_camera import camera_from_alignment
from worker.virtual_camera import VirtualCamera

W = H = 384


def _cam(cx: float, cy: float, yaw: float, ext: float) -> VirtualCamera:
    return VirtualCamera(np.eye(4), (cx, cy), yaw, ext, ext, 50.0)


def _similarity_between(render: VirtualCamera, tile: VirtualCamera) -> np.ndarray:
    """The exact render→tile pixel similarity of two nadir cameras (through the plane)."""
    pts = np.array([[0.0, 0.0], [W, 0.0], [0.0, H], [W, H]])
    src = pts
    dst = tile.plane_to_pixel(render.pixel_to_plane(pts, W, H), W, H)
    # Least squares for [a -b tx; b a ty].
    A = np.zeros((8, 4))
    A[0::2] = np.c_[src[:, 0], -src[:, 1], np.ones(4), np.zeros(4)]
    A[1::2] = np.c_[src[:, 1], src[:, 0], np.zeros(4), np.ones(4)]
    a, b, tx, ty = np.linalg.lstsq(A, dst.reshape(-1), rcond=None)[0]
    return np.array([[a, -b, tx], [b, a, ty]])


@pytest.mark.parametrize(
    "tile",
    [
        _cam(10.0, -5.0, 0.0, 80.0),
        _cam(-3.0, 4.0, math.radians(40), 120.0),
        _cam(0.0, 0.0, math.radians(-170), 60.0),
    ],
)
def test_recovers_the_tile_camera(tile: VirtualCamera) -> None:
    render = _cam(0.0, 0.0, math.radians(25), 100.0)
    cand = camera_from_alignment(render, _similarity_between(render, tile), W, H)
    assert cand.center_xy == pytest.approx(tile.center_xy, abs=1e-6)
    assert cand.extent_w == pytest.approx(tile.extent_w, rel=1e-9)
    assert math.cos(cand.yaw - tile.yaw) == pytest.approx(1.0, abs=1e-9)
    # And it renders what the tile shows, pixel for pixel.
    q = np.array([[5.0, 7.0], [300.0, 20.0], [190.0, 380.0]])
    np.testing.assert_allclose(cand.pixel_to_plane(q, W, H), tile.pixel_to_plane(q, W, H))


def test_identity_alignment_keeps_the_camera() -> None:
    cam = _cam(1.0, 2.0, 0.3, 90.0)
    same = camera_from_alignment(cam, np.array([[1.0, 0, 0], [0, 1.0, 0]]), W, H)
    assert same.center_xy == pytest.approx(cam.center_xy)
    assert same.yaw == pytest.approx(cam.yaw)
    assert same.extent_w == pytest.approx(cam.extent_w)


def test_degenerate_alignment_is_refused() -> None:
    with pytest.raises(ValueError, match="no alignment"):
        camera_from_alignment(_cam(0, 0, 0, 1), None, W, H)
    with pytest.raises(ValueError, match="degenerate"):
        camera_from_alignment(_cam(0, 0, 0, 1), np.zeros((2, 3)), W, H)
