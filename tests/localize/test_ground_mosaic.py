"""The ground mosaic warps oblique photos of a plane back into the plane's own top-down view."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from worker.ground_mosaic import GroundMosaic, MosaicView, render_reference
from worker.virtual_camera import VirtualCamera

TEX = 512  # texture pixels across the ground square [-1, 1]^2 (world z = 0)


def _texture(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = rng.integers(0, 256, (TEX // 8, TEX // 8, 3), dtype=np.uint8)
    tex = cv2.resize(noise, (TEX, TEX), interpolation=cv2.INTER_CUBIC)
    for i in range(0, TEX, 64):  # lines, so the comparison sees geometry, not only colour
        cv2.line(tex, (i, 0), (TEX - i, TEX - 1), (255, 255, 255), 3)
    return tex


def _look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z])
    T[:3, 3] = -T[:3, :3] @ centre
    return T


def _photo(tex: np.ndarray, viewmat: np.ndarray, K: np.ndarray, size: int) -> np.ndarray:
    """The pinhole image of the textured plane z = 0 (a homography of the texture)."""
    tex_to_xy = np.array([[2 / TEX, 0, -1 + 1 / TEX], [0, 2 / TEX, -1 + 1 / TEX], [0, 0, 1]])
    H = K @ viewmat[:3, [0, 1, 3]] @ tex_to_xy
    return cv2.warpPerspective(tex, H, (size, size), flags=cv2.INTER_LINEAR)


def _expected(tex: np.ndarray, camera: VirtualCamera, size: int) -> np.ndarray:
    uv = np.stack(np.meshgrid(np.arange(size), np.arange(size)), axis=-1).reshape(-1, 2) + 0.5
    xy = camera.pixel_to_plane(uv, size, size)
    px = ((xy + 1) * TEX / 2 - 0.5).astype(np.float32).reshape(size, size, 2)
    return cv2.remap(tex, px[..., 0], px[..., 1], cv2.INTER_LINEAR)


def _views(tex: np.ndarray) -> list[MosaicView]:
    K = np.array([[300.0, 0, 160], [0, 300.0, 160], [0, 0, 1]])
    out = []
    for ang in np.linspace(0, 2 * np.pi, 4, endpoint=False):
        c = np.array([1.6 * np.cos(ang), 1.6 * np.sin(ang), 1.8])
        T = _look_at(c, np.zeros(3))
        out.append(MosaicView(_photo(tex, T, K, 320), T, K))
    return out


def test_mosaic_reproduces_the_plane_seen_from_above() -> None:
    tex = _texture()
    cam = VirtualCamera(np.eye(4), (0.05, -0.1), 0.3, 1.0, 1.0, 3.0)
    mosaic = GroundMosaic(_views(tex), 128).render(cam)
    want = _expected(tex, cam, 128)
    assert mosaic.mask.mean() > 0.95
    diff = np.abs(mosaic.image.astype(float) - want.astype(float))[mosaic.mask]
    assert diff.mean() < 12, diff.mean()
    # and it is not just any texture: a shifted camera's expectation differs a lot
    other = _expected(tex, VirtualCamera(np.eye(4), (0.3, 0.2), 0.3, 1.0, 1.0, 3.0), 128)
    assert np.abs(mosaic.image.astype(float) - other.astype(float))[mosaic.mask].mean() > 30


def test_mosaic_masks_ground_no_view_sees() -> None:
    tex = _texture()
    views = _views(tex)[:1]
    cam = VirtualCamera(np.eye(4), (0.0, 0.0), 0.0, 8.0, 8.0, 3.0)  # far wider than the photo
    r = GroundMosaic(views, 96).render(cam)
    assert 0.0 < r.mask.mean() < 0.5
    assert not r.image[~r.mask].any()


def test_mosaic_needs_a_view() -> None:
    with pytest.raises(ValueError, match="at least one registered view"):
        GroundMosaic([], 64)


@pytest.mark.parametrize("cam", [
    VirtualCamera(np.eye(4), (0.05, -0.1), 0.3, 1.0, 1.0, 3.0),
    VirtualCamera(np.eye(4), (0.0, 0.0), 0.0, 8.0, 8.0, 3.0),  # wider than the photos
    VirtualCamera(np.eye(4), (0.9, 0.7), -1.2, 0.4, 0.4, 3.0),  # off centre, rotated
], ids=["centre", "wide", "corner"])
def test_mosaic_kernels_equal_the_numpy_reference(cam: VirtualCamera) -> None:
    tex = _texture(3)
    views = _views(tex)
    away = _look_at(np.array([0.0, 0.0, 2.0]), np.array([0.3, 0.0, 5.0]))
    views.append(MosaicView(views[0].image, away, views[0].K))  # the plane is behind it
    mosaic = GroundMosaic(views, 96)
    got = mosaic.render(cam)
    want = render_reference(mosaic, cam)
    want_image, want_mask = want.image, want.mask
    assert want_mask.any()
    assert np.array_equal(got.mask, want_mask)
    assert np.array_equal(got.image, want_image)
