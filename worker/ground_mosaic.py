"""A top-down view made from the drone photos themselves: each virtual-camera pixel is a point
on the RANSAC ground plane, looked up in the registered drone images (plane-induced warping).

Our addition to the paper's renders. CPU-trained splats of high, shallow flights render blur in
which the true tile verifies with 2–3 inliers (``bench/modes.py --suite``, ``tall-oblique``), yet
the photos hold the ground's detail at their own resolution. Warping them onto the ground plane
keeps that detail exactly where the plane is right (roads, markings, grass, parking) and displaces
what stands above it (roofs, lean of facades) — a satellite tile shows the ground at the same place,
so matching verification has geometry to hold on to that the splats lost. The mosaic is drawn in
the same ``VirtualCamera`` frame as the splat render, so a verified alignment means the same thing
for either and the geo-fix is unchanged.

Each pixel takes the colour of the view that resolves the ground there best (most image pixels per
ground unit: close and steep), blended softly with the next best so seams do not make corners
that SIFT would take for structure. Occlusion by buildings is not modelled (no depth is used).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from worker import _mosaic_kernels as _kernels
from worker.render_types import Render
from worker.surface import SplatSurface
from worker.virtual_camera import VirtualCamera


@dataclass(frozen=True)
class MosaicView:
    image: np.ndarray  # [H, W, 3] uint8 RGB, the registered (undistorted PINHOLE) image
    viewmat: np.ndarray  # world-to-camera 4x4, OpenCV axes
    K: np.ndarray  # 3x3


class GroundMosaic:
    """Renders of the ground plane (scene z = 0) at a virtual camera.

    ``sharpness``: exponent on the per-view resolution weight (large: the best view alone,
    small: an average that blurs where the plane is wrong).
    """

    def __init__(self, views: Sequence[MosaicView], size: int, sharpness: float = 8.0,
                 surface: SplatSurface | None = None) -> None:
        if not views:
            raise ValueError("a ground mosaic needs at least one registered view")
        self.views = list(views)
        self.size = size
        self.sharpness = sharpness
        self.surface = surface  # None: the ground plane; else a true orthophoto on it
        # Down-sampled copies, so a view seen at a coarser mosaic scale is not aliased by remap.
        self._pyramids = [_pyramid(v.image) for v in self.views]

    def render(self, camera: VirtualCamera) -> Render:
        if self.surface is not None:
            return self._render_on_surface(camera, self.surface)
        s = self.size
        ground_px = camera.extent_w / s  # scene units per mosaic pixel
        acc = np.zeros((s, s, 3), np.float32)
        wsum = np.zeros((s, s), np.float32)
        wgt = np.empty((s, s), np.float32)
        res = np.empty(s * s, np.float64)  # the image resolution at the pixels each view covers
        coeffs = np.empty(13, np.float64)
        plane = _pixel_plane(camera, s)
        for v in _plane_views(self, camera, plane):
            coeffs[:] = (*v.cam[2], *plane[0], *plane[1], *v.c_scene, v.K[0, 0] * v.c_scene[2])
            n = _kernels.view_resolution(coeffs, v.footprint, ground_px, res, wgt)
            if not n:
                continue
            colour = _level_colour(v, float(np.median(res[:n])) * ground_px, s)
            wgt **= self.sharpness  # numpy's power, as before the kernels
            _kernels.accumulate(colour, wgt, acc, wsum)
        return _blend(acc, wsum)

    def _render_on_surface(self, camera: VirtualCamera, surface: SplatSurface) -> Render:
        """Each pixel is the splats' surface point under it, coloured by the views that see it
        (depth test against each view's own depth map) and resolve it best."""
        s = self.size
        frame = np.asarray(camera.frame, float)
        uv = np.stack(np.meshgrid(np.arange(s), np.arange(s)), axis=-1).reshape(-1, 2) + 0.5
        xy = camera.pixel_to_plane(uv.astype(float), s, s)
        h = surface.heights(camera, s).reshape(-1).astype(float)
        pts = np.c_[xy, h, np.ones(len(h))] @ np.linalg.inv(frame).T  # world, homogeneous
        ground_px = camera.extent_w / s
        acc = np.zeros((s * s, 3), np.float32)
        wsum = np.zeros(s * s, np.float32)
        for k, (view, pyramid) in enumerate(zip(self.views, self._pyramids, strict=True)):
            img_h, img_w = view.image.shape[:2]
            cam = pts @ np.asarray(view.viewmat, float)[:3].T
            z = cam[:, 2]
            front = z > 1e-9
            zs = np.where(front, z, 1.0)
            K = np.asarray(view.K, float)
            u = K[0, 0] * cam[:, 0] / zs + K[0, 2]
            v = K[1, 1] * cam[:, 1] / zs + K[1, 2]
            inside = front & (u >= 0) & (u < img_w) & (v >= 0) & (v < img_h)
            if not inside.any():
                continue
            depth, ds = surface.depth(k, view.viewmat, K, img_w, img_h)
            near = cv2.remap(np.minimum(depth, 1e30).astype(np.float32),
                             (u * ds - 0.5).astype(np.float32).reshape(s, s),
                             (v * ds - 0.5).astype(np.float32).reshape(s, s),
                             cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(-1)
            seen = inside & (z <= near * (1.0 + surface.config.occlusion_tol))
            if not seen.any():
                continue
            centre = -view.viewmat[:3, :3].T @ view.viewmat[:3, 3]
            c_scene = frame[:3, :3] @ centre + frame[:3, 3]
            d = np.c_[xy, h] - c_scene
            ray = np.linalg.norm(d, axis=1)
            res = np.where(seen, K[0, 0] * np.abs(d[:, 2]) / (zs * ray), 0.0)
            level_px = float(np.median(res[seen])) * ground_px
            level = int(np.clip(np.floor(np.log2(max(level_px, 1.0))), 0, len(pyramid) - 1))
            sc = 0.5**level
            mx = (u * sc - 0.5).astype(np.float32).reshape(s, s)
            my = (v * sc - 0.5).astype(np.float32).reshape(s, s)
            colour = cv2.remap(pyramid[level], mx, my, cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE).reshape(-1, 3)
            wgt = np.where(seen, np.clip(res * ground_px, 1e-3, 1e3), 0.0).astype(np.float32)
            wgt **= self.sharpness
            acc += colour.astype(np.float32) * wgt[:, None]
            wsum += wgt
        mask = wsum > 0
        out = np.zeros((s * s, 3), np.float32)
        out[mask] = acc[mask] / wsum[mask, None]
        img = np.clip(out + 0.5, 0, 255).astype(np.uint8).reshape(s, s, 3)
        return Render(img, mask.reshape(s, s), "mosaic")


def render_reference(mosaic: GroundMosaic, camera: VirtualCamera) -> Render:
    """``mosaic.render(camera)`` on the ground plane in numpy alone, as it was computed before
    the kernels (worker/_mosaic_kernels.py): their specification, which they equal to the bit
    (tests/localize/test_ground_mosaic.py; bench/mosaic.py times both)."""
    s = mosaic.size
    ii, jj = np.meshgrid(np.arange(s, dtype=np.float32), np.arange(s, dtype=np.float32))
    ground_px = camera.extent_w / s
    acc = np.zeros((s, s, 3), np.float32)
    wsum = np.zeros((s, s), np.float32)
    plane = _pixel_plane(camera, s)
    for v in _plane_views(mosaic, camera, plane):
        cam, c_scene = v.cam, v.c_scene
        z = cam[2, 0] * ii + cam[2, 1] * jj + cam[2, 2]  # depth along the optical axis
        front = z > 1e-9
        # Image pixels per ground unit: focal / depth, times how squarely the ray meets the
        # plane (camera height over the plane / ray length).
        x = plane[0, 0] * ii + plane[0, 1] * jj + plane[0, 2] - c_scene[0]
        y = plane[1, 0] * ii + plane[1, 1] * jj + plane[1, 2] - c_scene[1]
        ray = np.sqrt(x * x + y * y + c_scene[2] ** 2)
        res = np.where(front, v.K[0, 0] * c_scene[2] / (np.where(front, z, 1) * ray), 0)
        inside = v.footprint.astype(bool) & front & (res > 0)
        if not inside.any():
            continue
        colour = _level_colour(v, float(np.median(res[inside])) * ground_px, s)
        # In image px per mosaic px (order 1), so the power neither overflows nor vanishes.
        wgt = np.where(inside, np.clip(res * ground_px, 1e-3, 1e3), 0.0).astype(np.float32)
        wgt **= mosaic.sharpness
        acc += colour.astype(np.float32) * wgt[..., None]
        wsum += wgt
    return _blend(acc, wsum)


@dataclass(frozen=True)
class _PlaneView:
    """One registered view as the plane mosaic uses it at one virtual camera."""

    pyramid: list[np.ndarray]
    K: np.ndarray
    cam: np.ndarray  # 3x3: camera xyz of mosaic pixel (i, j, 1)
    H: np.ndarray  # 3x3 homography: mosaic pixel -> image pixel
    c_scene: np.ndarray  # the camera centre in the scene frame
    footprint: np.ndarray  # [S, S] uint8: 1 where the image lands


def _pixel_plane(camera: VirtualCamera, s: int) -> np.ndarray:
    """4x3: mosaic pixel (i, j, 1) (centre at +0.5) -> homogeneous scene point on z = 0."""
    origin = camera.pixel_to_plane(np.array([[0.5, 0.5]]), s, s)[0]
    du = camera.pixel_to_plane(np.array([[1.5, 0.5]]), s, s)[0] - origin
    dv = camera.pixel_to_plane(np.array([[0.5, 1.5]]), s, s)[0] - origin
    return np.array([[du[0], dv[0], origin[0]], [du[1], dv[1], origin[1]], [0, 0, 0],
                     [0, 0, 1.0]])  # fmt: skip


def _plane_views(mosaic: GroundMosaic, camera: VirtualCamera,
                 plane: np.ndarray) -> Iterator[_PlaneView]:
    s = mosaic.size
    frame = np.asarray(camera.frame, float)
    world_from_pixel = np.linalg.inv(frame) @ plane  # 4x3
    for view, pyramid in zip(mosaic.views, mosaic._pyramids, strict=True):
        K = np.asarray(view.K, float)
        cam = np.asarray(view.viewmat, float)[:3] @ world_from_pixel
        H = K @ cam
        centre = -view.viewmat[:3, :3].T @ view.viewmat[:3, 3]
        h, w = view.image.shape[:2]
        footprint = cv2.warpPerspective(
            np.ones((h, w), np.uint8), H, (s, s),
            flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderValue=0,
        )  # fmt: skip
        yield _PlaneView(pyramid, K, cam, H, frame[:3, :3] @ centre + frame[:3, 3], footprint)


def _level_colour(v: _PlaneView, level_px: float, s: int) -> np.ndarray:
    """The view warped into the mosaic from the pyramid level whose pixel is about one mosaic
    pixel (``level_px``: image pixels per mosaic pixel, the median over the view): no
    aliasing."""
    level = int(np.clip(np.floor(np.log2(max(level_px, 1.0))), 0, len(v.pyramid) - 1))
    scale = 0.5**level
    to_level = np.array([[scale, 0, 0.5 * scale - 0.5], [0, scale, 0.5 * scale - 0.5],
                         [0, 0, 1]])  # fmt: skip
    return cv2.warpPerspective(
        v.pyramid[level], to_level @ v.H, (s, s),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE,
    )  # fmt: skip


def _blend(acc: np.ndarray, wsum: np.ndarray) -> Render:
    mask = wsum > 0
    out = np.zeros(acc.shape, np.float32)
    out[mask] = acc[mask] / wsum[mask, None]
    return Render(np.clip(out + 0.5, 0, 255).astype(np.uint8), mask, "mosaic")

def _pyramid(image: np.ndarray, levels: int = 5) -> list[np.ndarray]:
    out = [np.ascontiguousarray(image)]
    for _ in range(levels - 1):
        if min(out[-1].shape[:2]) < 16:
            break
        out.append(cv2.pyrDown(out[-1]))
    return out
