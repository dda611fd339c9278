"""The orthophoto keeps what stands on the ground where a satellite sees it; the plane mosaic
smears it. The scene is a real splat model (a textured ground and a raised block), the drone
photos are its own pinhole renders, so the orthophoto has a right answer: the model's own
orthographic render."""

from __future__ import annotations

import math

import numpy as np
import torch

from worker.ground_mosaic import GroundMosaic, MosaicView
from worker.splat.model import GaussianModel
from worker.surface import SplatSurface
from worker.synth.geometry import look_at
from worker.virtual_camera import VirtualCamera

BLOCK = 0.35  # half-width of the raised block, world units
BLOCK_H = 0.6  # its height (the ground square is [-1, 1]^2)


def _scene(seed: int = 0) -> GaussianModel:
    rng = np.random.default_rng(seed)
    g = np.linspace(-1, 1, 90)
    gx, gy = np.meshgrid(g, g)
    ground = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    t = np.linspace(-BLOCK, BLOCK, 71)
    tx, ty = np.meshgrid(t, t)
    top = np.c_[tx.ravel(), ty.ravel(), np.full(tx.size, BLOCK_H)]
    walls = []
    for z in np.linspace(0.01, BLOCK_H, 60):
        for s in t:
            walls += [[s, -BLOCK, z], [s, BLOCK, z], [-BLOCK, s, z], [BLOCK, s, z]]
    pts = np.vstack([ground[np.max(np.abs(ground[:, :2]), axis=1) > BLOCK], top, walls])
    # Blocky colours, so a misplaced patch shows: ground in 0.2-unit cells, a checker of 0.2 on
    # top (about 11 px a cell in the photos: finer would measure their blur, not the geometry).
    cell = np.floor((pts[:, :2] + 1) / 0.2).astype(int)
    colours = rng.uniform(0.1, 0.9, (20, 20, 3))[cell[:, 0] % 20, cell[:, 1] % 20]
    on_top = pts[:, 2] >= BLOCK_H - 1e-9
    chk = (np.floor(pts[on_top, 0] / 0.2) + np.floor(pts[on_top, 1] / 0.2)) % 2
    colours[on_top] = np.where(chk[:, None] > 0, [0.95, 0.9, 0.2], [0.1, 0.1, 0.6])
    model = GaussianModel.from_points(pts, colours.astype(np.float32), initial_opacity=0.99)
    # Small Gaussians: a photo sees a splat surface about 2 sigma above the centres, which the
    # height map (centres) does not have; trained splats flatten onto surfaces instead.
    model.log_scales.data -= math.log(2.0)
    return model


def _photos(model: GaussianModel, n: int = 6, size: int = 192) -> list[MosaicView]:
    K = np.array([[200.0, 0, size / 2], [0, 200.0, size / 2], [0, 0, 1]])
    views = []
    for ang in np.linspace(0, 2 * math.pi, n, endpoint=False):
        c = np.array([2.2 * math.cos(ang), 2.2 * math.sin(ang), 2.6])
        vm = look_at(c, np.zeros(3))
        with torch.no_grad():
            img, _, _ = model.render(torch.tensor(vm, dtype=torch.float32),
                                     torch.tensor(K, dtype=torch.float32), size, size)
        rgb = (img.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
        views.append(MosaicView(rgb, vm, K))
    return views


def _ortho(model: GaussianModel, camera: VirtualCamera, size: int) -> np.ndarray:
    with torch.no_grad():
        img, _, _ = model.render(torch.tensor(camera.to_viewmat(), dtype=torch.float32),
                                 torch.tensor(camera.K(size, size), dtype=torch.float32),
                                 size, size, "ortho")
    return img.clamp(0, 1).numpy() * 255


def test_orthophoto_puts_the_block_where_it_stands_and_the_plane_mosaic_does_not() -> None:
    model = _scene()
    views = _photos(model)
    size = 96
    cam = VirtualCamera(np.eye(4), (0.0, 0.0), 0.0, 1.6, 1.6, 5.0)
    truth = _ortho(model, cam, size)
    plane = GroundMosaic(views, size).render(cam)
    ortho = GroundMosaic(views, size, surface=SplatSurface(model, np.eye(4))).render(cam)
    uv = (np.stack(np.meshgrid(np.arange(size), np.arange(size)), -1).reshape(-1, 2) + 0.5)
    xy = cam.pixel_to_plane(uv, size, size).reshape(size, size, 2)
    roof = np.max(np.abs(xy), axis=-1) < BLOCK * 0.8

    def err(r: np.ndarray, where: np.ndarray) -> float:
        ok = where & plane.mask & ortho.mask
        return float(np.abs(r.astype(float) - truth)[ok].mean())

    assert roof.sum() > 500
    assert ortho.mask[roof].mean() > 0.95
    roof_ortho, roof_plane = err(ortho.image, roof), err(plane.image, roof)
    assert roof_ortho < 25, roof_ortho
    assert roof_plane > 2 * roof_ortho, (roof_plane, roof_ortho)
    # and the open ground stays as good as the plane mosaic makes it
    ground = np.max(np.abs(xy), axis=-1) > BLOCK + 0.25
    assert err(ortho.image, ground) < err(plane.image, ground) + 8


def test_surface_heights_and_depths() -> None:
    model = _scene()
    size = 64
    cam = VirtualCamera(np.eye(4), (0.0, 0.0), 0.0, 1.6, 1.6, 5.0)
    surf = SplatSurface(model, np.eye(4))
    h = surf.heights(cam, size)
    uv = (np.stack(np.meshgrid(np.arange(size), np.arange(size)), -1).reshape(-1, 2) + 0.5)
    xy = cam.pixel_to_plane(uv, size, size).reshape(size, size, 2)
    inner = np.max(np.abs(xy), axis=-1) < BLOCK * 0.7
    outer = np.max(np.abs(xy), axis=-1) > BLOCK + 0.2
    assert abs(np.median(h[inner]) - BLOCK_H) < 0.05
    assert abs(np.median(h[outer])) < 0.05
    # a view straight down from 3 units above: the roof is 2.4 away, the ground 3
    vm = look_at(np.array([0.0, 0.001, 3.0]), np.zeros(3))
    K = np.array([[100.0, 0, 32], [0, 100.0, 32], [0, 0, 1]])
    depth, scale = surf.depth(0, vm, K, 64, 64)
    assert scale == surf.config.depth_scale and depth.shape == (32, 32)
    assert abs(depth[16, 16] - (3.0 - BLOCK_H)) < 0.08
    assert abs(depth[2, 2] - math.hypot(3.0, 0.0)) < 0.3 or depth[2, 2] > 2.9
