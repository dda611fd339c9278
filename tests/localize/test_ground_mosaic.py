"""The ground mosaic warps oblique photos of a plane back into the plane's own top-down view."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from worker.ground_mosaic import GroundMosaic, MosaicView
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


def _numpy_render(mosaic: GroundMosaic, camera: VirtualCamera) -> tuple[np.ndarray, np.ndarray]:
    """The mosaic as numpy computed it before the kernels (worker/_mosaic_kernels.py): the
    reference they must equal to the bit."""
    s = mosaic.size
    frame = np.asarray(camera.frame, float)
    origin = camera.pixel_to_plane(np.array([[0.5, 0.5]]), s, s)[0]
    du = camera.pixel_to_plane(np.array([[1.5, 0.5]]), s, s)[0] - origin
    dv = camera.pixel_to_plane(np.array([[0.5, 1.5]]), s, s)[0] - origin
    plane = np.array([[du[0], dv[0], origin[0]], [du[1], dv[1], origin[1]], [0, 0, 0],
                      [0, 0, 1.0]])
    world_from_pixel = np.linalg.inv(frame) @ plane
    ii, jj = np.meshgrid(np.arange(s, dtype=np.float32), np.arange(s, dtype=np.float32))
    ground_px = camera.extent_w / s
    acc = np.zeros((s, s, 3), np.float32)
    wsum = np.zeros((s, s), np.float32)
    for view, pyramid in zip(mosaic.views, mosaic._pyramids, strict=True):
        K = np.asarray(view.K, float)
        cam = np.asarray(view.viewmat, float)[:3] @ world_from_pixel
        H = K @ cam
        z = cam[2, 0] * ii + cam[2, 1] * jj + cam[2, 2]
        front = z > 1e-9
        if not front.any():
            continue
        centre = -view.viewmat[:3, :3].T @ view.viewmat[:3, 3]
        c_scene = frame[:3, :3] @ centre + frame[:3, 3]
        x = plane[0, 0] * ii + plane[0, 1] * jj + plane[0, 2] - c_scene[0]
        y = plane[1, 0] * ii + plane[1, 1] * jj + plane[1, 2] - c_scene[1]
        ray = np.sqrt(x * x + y * y + c_scene[2] ** 2)
        res = np.where(front, K[0, 0] * c_scene[2] / (np.where(front, z, 1) * ray), 0)
        h, w = view.image.shape[:2]
        inside = cv2.warpPerspective(
            np.ones((h, w), np.uint8), H, (s, s),
            flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderValue=0,
        ).astype(bool) & front & (res > 0)
        if not inside.any():
            continue
        level_px = float(np.median(res[inside])) * ground_px
        level = int(np.clip(np.floor(np.log2(max(level_px, 1.0))), 0, len(pyramid) - 1))
        scale = 0.5**level
        to_level = np.array([[scale, 0, 0.5 * scale - 0.5], [0, scale, 0.5 * scale - 0.5],
                             [0, 0, 1]])
        colour = cv2.warpPerspective(
            pyramid[level], to_level @ H, (s, s),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE,
        )
        wgt = np.where(inside, np.clip(res * ground_px, 1e-3, 1e3), 0.0).astype(np.float32)
        wgt **= mosaic.sharpness
        acc += colour.astype(np.float32) * wgt[..., None]
        wsum += wgt
    mask = wsum > 0
    out = np.zeros((s, s, 3), np.float32)
    out[mask] = acc[mask] / wsum[mask, None]
    return np.clip(out + 0.5, 0, 255).astype(np.uint8), mask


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
    want_image, want_mask = _numpy_render(mosaic, cam)
    assert want_mask.any()
    assert np.array_equal(got.mask, want_mask)
    assert np.array_equal(got.image, want_image)
