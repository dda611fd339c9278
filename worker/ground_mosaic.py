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

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from worker.localize.refinement import Render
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

    def __init__(self, views: Sequence[MosaicView], size: int, sharpness: float = 8.0) -> None:
        if not views:
            raise ValueError("a ground mosaic needs at least one registered view")
        self.views = list(views)
        self.size = size
        self.sharpness = sharpness
        # Down-sampled copies, so a view seen at a coarser mosaic scale is not aliased by remap.
        self._pyramids = [_pyramid(v.image) for v in self.views]

    def render(self, camera: VirtualCamera) -> Render:
        s = self.size
        uv = (np.stack(np.meshgrid(np.arange(s), np.arange(s)), axis=-1).reshape(-1, 2) + 0.5)
        xy = camera.pixel_to_plane(uv, s, s)
        scene = np.concatenate([xy, np.zeros((len(xy), 1)), np.ones((len(xy), 1))], axis=1)
        world = scene @ np.linalg.inv(np.asarray(camera.frame, float)).T
        ground_px = camera.extent_w / s  # scene units per mosaic pixel
        acc = np.zeros((s * s, 3))
        wsum = np.zeros(s * s)
        for view, pyramid in zip(self.views, self._pyramids, strict=True):
            cam = world @ np.asarray(view.viewmat, float).T
            z = cam[:, 2]
            front = z > 1e-9
            if not front.any():
                continue
            zf = np.where(front, z, 1.0)
            K = np.asarray(view.K, float)
            u = K[0, 0] * cam[:, 0] / zf + K[0, 2]
            v = K[1, 1] * cam[:, 1] / zf + K[1, 2]
            h, w = view.image.shape[:2]
            inside = front & (u >= 0) & (u < w - 1) & (v >= 0) & (v < h - 1)
            if not inside.any():
                continue
            # Image pixels per ground unit: focal / depth, times how squarely the ray meets the
            # plane (the plane normal is scene z; the ray's cosine is the depth of the camera
            # above the plane over the ray length).
            centre = -view.viewmat[:3, :3].T @ view.viewmat[:3, 3]
            centre_scene = np.asarray(camera.frame, float)[:3, :3] @ centre + np.asarray(
                camera.frame, float
            )[:3, 3]
            ray = np.linalg.norm(world[:, :3] - centre, axis=1)
            cos = np.clip(centre_scene[2] / np.maximum(ray, 1e-12), 0.0, 1.0)
            res = K[0, 0] / zf * cos  # image px per scene unit
            # Pick the pyramid level whose pixel is about one mosaic pixel here.
            level_px = float(np.median(res[inside])) * ground_px
            level = int(np.clip(np.floor(np.log2(max(level_px, 1.0))), 0, len(pyramid) - 1))
            scale = 0.5**level
            img = pyramid[level]
            mu = ((u + 0.5) * scale - 0.5).astype(np.float32).reshape(s, s)
            mv = ((v + 0.5) * scale - 0.5).astype(np.float32).reshape(s, s)
            colour = cv2.remap(img, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            # In image px per mosaic px (order 1), so the power neither overflows nor vanishes.
            wgt = np.where(inside, res * ground_px, 0.0) ** self.sharpness
            acc += colour.reshape(-1, 3).astype(np.float64) * wgt[:, None]
            wsum += wgt
        mask = wsum > 0
        out = np.zeros((s * s, 3))
        out[mask] = acc[mask] / wsum[mask, None]
        image = np.clip(out + 0.5, 0, 255).astype(np.uint8).reshape(s, s, 3)
        return Render(image, mask.reshape(s, s))


def _pyramid(image: np.ndarray, levels: int = 5) -> list[np.ndarray]:
    out = [np.ascontiguousarray(image)]
    for _ in range(levels - 1):
        if min(out[-1].shape[:2]) < 16:
            break
        out.append(cv2.pyrDown(out[-1]))
    return out
