"""Rendering a :class:`~worker.synth.town.Town`: perspective drone views and orthographic tops.

Perspective views march each pixel ray through the heightfield (numba); a ray that enters a
taller building cell from the side is a wall hit and is coloured by the facade texture
(floors of windows). Top surfaces use the albedo grid. Both get Lambert sun shading with cast
shadows (a second march towards the sun) and a camera response (gain, gamma, blur, noise), so
drone and satellite imagery can differ in illumination exactly as real sources do.

Cameras follow the team convention: OpenCV axes (x right, y down, z forward), ``viewmat`` is
world-to-camera 4x4, pixel centres at +0.5.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np

from worker.numba_cache import ensure_cache_dir
from worker.synth.town import Town

ensure_cache_dir(__file__)  # before the cache=True kernels below

_SKY = np.array([0.70, 0.78, 0.90], np.float32)
_GLASS = np.array([0.12, 0.16, 0.22], np.float32)


@dataclass(frozen=True)
class Lighting:
    """Sun and sensor response. Azimuth is clockwise from north (+y) towards east (+x)."""

    sun_azimuth_deg: float = 135.0
    sun_elevation_deg: float = 55.0
    ambient: float = 0.38
    gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gamma: float = 1.0  # output = (gain * linear) ** (1 / gamma)
    blur_sigma: float = 0.0  # pixels
    noise_std: float = 0.0  # 0..1 units, Gaussian, seeded
    haze_m: float = 0.0  # distance scale of aerial perspective; 0 disables

    @property
    def sun_dir(self) -> np.ndarray:
        az, el = np.radians(self.sun_azimuth_deg), np.radians(self.sun_elevation_deg)
        return np.array(
            [np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)], np.float64
        )


# Drone camera: afternoon sun from the south-west, neutral response, mild haze.
DRONE_LIGHTING = Lighting(
    sun_azimuth_deg=215.0, sun_elevation_deg=50.0, ambient=0.40, gamma=1.1, haze_m=2500.0
)
# Satellite: morning sun from the south-east (other shadow side), warmer, flatter, softer.
SATELLITE_LIGHTING = Lighting(
    sun_azimuth_deg=140.0,
    sun_elevation_deg=62.0,
    ambient=0.40,
    gain=(1.08, 1.0, 0.86),
    gamma=1.35,
    blur_sigma=0.7,
    noise_std=0.015,
)


@numba.njit(cache=True, fastmath=True)
def _h(height, x, y, x0, y0, inv_cell):  # pragma: no cover - numba
    c = int(np.floor((x - x0) * inv_cell))
    r = int(np.floor((y - y0) * inv_cell))
    if r < 0 or c < 0 or r >= height.shape[0] or c >= height.shape[1]:
        return 0.0, r, c
    return height[r, c], r, c


@numba.njit(cache=True, fastmath=True)
def _march(orig, dirs, height, x0, y0, cell, hmax, step, pos, kind):  # pragma: no cover
    """kind: -1 sky, 0 top surface, 1 wall facing +-x, 2 wall facing +-y."""
    inv = 1.0 / cell
    for k in range(dirs.shape[0]):
        ox, oy, oz = orig[0], orig[1], orig[2]
        dx, dy, dz = dirs[k, 0], dirs[k, 1], dirs[k, 2]
        kind[k] = -1
        if dz > -1e-6:
            continue
        t = 0.0
        if oz > hmax:
            t = (oz - hmax) / (-dz)
        t_end = oz / (-dz) + step  # the ground z = 0 is always hit by then
        t_prev = t
        while t <= t_end:
            z = oz + t * dz
            h, _, _ = _h(height, ox + t * dx, oy + t * dy, x0, y0, inv)
            if z <= h:
                break
            t_prev = t
            t += step
        lo, hi = t_prev, t
        for _ in range(14):
            mid = 0.5 * (lo + hi)
            h, _, _ = _h(height, ox + mid * dx, oy + mid * dy, x0, y0, inv)
            if oz + mid * dz <= h:
                hi = mid
            else:
                lo = mid
        h_in, r_in, c_in = _h(height, ox + hi * dx, oy + hi * dy, x0, y0, inv)
        _, r_out, c_out = _h(height, ox + lo * dx, oy + lo * dy, x0, y0, inv)
        z_in = oz + hi * dz
        pos[k, 0] = ox + hi * dx
        pos[k, 1] = oy + hi * dy
        if (r_in != r_out or c_in != c_out) and h_in - z_in > 0.3:
            pos[k, 2] = z_in
            kind[k] = 1 if c_in != c_out else 2
        else:
            pos[k, 2] = h_in
            kind[k] = 0


@numba.njit(cache=True, fastmath=True)
def _shadow(pos, offs, sun, height, x0, y0, cell, hmax, step, lit):  # pragma: no cover
    inv = 1.0 / cell
    for k in range(pos.shape[0]):
        x, y, z = pos[k, 0] + offs[k, 0], pos[k, 1] + offs[k, 1], pos[k, 2] + offs[k, 2]
        lit[k] = 1.0
        t = step
        while z + t * sun[2] < hmax:
            h, _, _ = _h(height, x + t * sun[0], y + t * sun[1], x0, y0, inv)
            if z + t * sun[2] < h - 1e-3:
                lit[k] = 0.0
                break
            t += step


def _bilinear(img: np.ndarray, town: Town, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sample a grid at world (x, y); mirrored outside so distant ground never runs out."""
    n_r, n_c = img.shape[:2]
    fc = (x - town.x0) / town.cell - 0.5
    fr = (y - town.y0) / town.cell - 0.5
    c0 = np.floor(fc).astype(np.int64)
    r0 = np.floor(fr).astype(np.int64)
    wc, wr = (fc - c0)[..., None], (fr - r0)[..., None]

    def mirror(i: np.ndarray, n: int) -> np.ndarray:
        i = np.mod(i, 2 * n)
        return np.where(i >= n, 2 * n - 1 - i, i)

    c0m, c1m = mirror(c0, n_c), mirror(c0 + 1, n_c)
    r0m, r1m = mirror(r0, n_r), mirror(r0 + 1, n_r)
    top = img[r0m, c0m] * (1 - wc) + img[r0m, c1m] * wc
    bot = img[r1m, c0m] * (1 - wc) + img[r1m, c1m] * wc
    return top * (1 - wr) + bot * wr


def _hash01(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Deterministic per-integer-triple pseudo random in [0, 1)."""
    h = (a.astype(np.int64) * 73856093) ^ (b.astype(np.int64) * 19349663) ^ (
        c.astype(np.int64) * 83492791
    )
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFF).astype(np.float32) / 65536.0


def wall_albedo(town: Town, bid: np.ndarray, s: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Facade texture at along-wall coordinate ``s`` (m) and height ``z`` (m): floors of 3 m
    with windows every 3.2 m; each window's tint is hashed so facades are not periodic."""
    base = town.facade[np.clip(bid, 0, max(len(town.facade) - 1, 0))] if len(town.facade) else (
        np.full(bid.shape + (3,), 0.7, np.float32)
    )
    floor_i, fz = np.floor(z / 3.0), np.mod(z, 3.0)
    col_i, fs = np.floor(s / 3.2), np.mod(s, 3.2)
    window = (fz > 0.9) & (fz < 2.3) & (fs > 0.7) & (fs < 2.5) & (z > 1.0)
    r = _hash01(bid, floor_i, col_i)
    glass = _GLASS * (0.6 + 1.4 * r[..., None])
    grime = 1.0 - 0.12 * _hash01(bid + 7, np.floor(z / 0.5), np.floor(s / 0.5))[..., None]
    return np.where(window[..., None], glass, base * grime).astype(np.float32)


def _shade(
    town: Town,
    pos: np.ndarray,
    kind: np.ndarray,
    dirs: np.ndarray,
    lighting: Lighting,
) -> np.ndarray:
    """Linear RGB of hit points (N, 3)."""
    sun = lighting.sun_dir
    n_pts = pos.shape[0]
    col = np.empty((n_pts, 3), np.float32)
    normals = np.zeros((n_pts, 3), np.float32)
    top, wall = kind == 0, kind > 0
    sky = kind < 0
    if top.any():
        col[top] = _bilinear(town.albedo, town, pos[top, 0], pos[top, 1])
        normals[top] = _bilinear(town.normal, town, pos[top, 0], pos[top, 1])
        inside = _inside(town, pos[top, 0], pos[top, 1])
        normals[np.flatnonzero(top)[~inside]] = (0, 0, 1)
    if wall.any():
        w_idx = np.flatnonzero(wall)
        xf = kind[w_idx] == 1
        nrm = np.zeros((len(w_idx), 3), np.float32)
        nrm[xf, 0] = -np.sign(dirs[w_idx[xf], 0])
        nrm[~xf, 1] = -np.sign(dirs[w_idx[~xf], 1])
        normals[w_idx] = nrm
        c = np.floor((pos[w_idx, 0] - town.x0) / town.cell).astype(np.int64)
        r = np.floor((pos[w_idx, 1] - town.y0) / town.cell).astype(np.int64)
        ny, nx = town.building_id.shape
        bid = town.building_id[np.clip(r, 0, ny - 1), np.clip(c, 0, nx - 1)]
        s = np.where(xf, pos[w_idx, 1], pos[w_idx, 0])
        col[w_idx] = wall_albedo(town, bid, s, pos[w_idx, 2])
    hit = ~sky
    lit = np.ones(n_pts, np.float32)
    if hit.any():
        h_idx = np.flatnonzero(hit)
        offs = (normals[h_idx] * (0.3 * town.cell) + np.array([0, 0, 0.02], np.float32)).astype(
            np.float64
        )
        lit_h = np.empty(len(h_idx), np.float64)
        _shadow(
            pos[h_idx].astype(np.float64), offs, sun, town.height, town.x0, town.y0, town.cell,
            town.hmax + 0.1, 0.5 * town.cell, lit_h,
        )
        lit[h_idx] = lit_h
    lambert = np.clip(normals @ sun.astype(np.float32), 0, 1)
    light = lighting.ambient * (_SKY / _SKY.mean()) + (1 - lighting.ambient) * (
        lambert * lit
    )[:, None] * np.array([1.0, 0.97, 0.9], np.float32)
    out = col * light
    out[sky] = _SKY
    return out


def _inside(town: Town, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    xmin, xmax, ymin, ymax = town.extent
    return (x >= xmin) & (x < xmax) & (y >= ymin) & (y < ymax)


def _respond(img: np.ndarray, lighting: Lighting, seed: int) -> np.ndarray:
    """Sensor response of a linear float image -> uint8 RGB."""
    out = np.clip(img * np.asarray(lighting.gain, np.float32), 0, 1) ** (1.0 / lighting.gamma)
    if lighting.blur_sigma > 0:
        out = cv2.GaussianBlur(out, (0, 0), lighting.blur_sigma)
    if lighting.noise_std > 0:
        out = out + np.random.default_rng(seed).normal(0, lighting.noise_std, out.shape)
    return (np.clip(out, 0, 1) * 255 + 0.5).astype(np.uint8)


def render_perspective(
    town: Town,
    viewmat: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    lighting: Lighting = DRONE_LIGHTING,
    noise_seed: int = 0,
) -> np.ndarray:
    """Pinhole render (uint8 RGB, H x W x 3) from a world-to-camera ``viewmat``."""
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    center = -R.T @ t
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    d_cam = np.stack(
        [(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1
    ).reshape(-1, 3)
    dirs = d_cam @ R  # = (R^T d)^T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    pos = np.empty_like(dirs)
    kind = np.empty(len(dirs), np.int8)
    _march(
        center.astype(np.float64), dirs, town.height, town.x0, town.y0, town.cell,
        town.hmax + 0.1, 0.5 * town.cell, pos, kind,
    )
    rgb = _shade(town, pos, kind, dirs, lighting)
    if lighting.haze_m > 0:
        dist = np.linalg.norm(pos - center, axis=1)
        f = (1 - np.exp(-dist / lighting.haze_m))[:, None]
        rgb = rgb * (1 - f) + _SKY * f
    return _respond(rgb.reshape(height, width, 3), lighting, noise_seed)


def topdown_grid(
    center_xy: tuple[float, float], extent_m: float, size: int, yaw_deg: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """World (x, y) of each pixel centre of a top-down view, each (size, size).

    ``yaw_deg = 0`` is north-up (image right = east, image down = south). A positive yaw
    rotates the view's up direction counter-clockwise from north (towards west)."""
    g = (np.arange(size) + 0.5) / size - 0.5
    a, b = np.meshgrid(g * extent_m, g * extent_m)  # a: right, b: down, metres
    yaw = np.radians(yaw_deg)
    right = np.array([np.cos(yaw), np.sin(yaw)])
    down = np.array([np.sin(yaw), -np.cos(yaw)])
    x = center_xy[0] + a * right[0] + b * down[0]
    y = center_xy[1] + a * right[1] + b * down[1]
    return x, y


def render_topdown(
    town: Town,
    center_xy: tuple[float, float],
    extent_m: float,
    size: int,
    yaw_deg: float = 0.0,
    lighting: Lighting = SATELLITE_LIGHTING,
    noise_seed: int = 0,
) -> np.ndarray:
    """Ideal orthographic nadir render (uint8 RGB, size x size) of ``extent_m`` metres around
    ``center_xy`` with the given yaw (0 = north-up) and lighting: the satellite-tile model."""
    x, y = topdown_grid(center_xy, extent_m, size, yaw_deg)
    x, y = x.ravel(), y.ravel()
    pos = np.stack([x, y, town.height_at(x, y)], axis=1).astype(np.float64)
    dirs = np.tile(np.array([0.0, 0.0, -1.0]), (len(x), 1))
    rgb = _shade(town, pos, np.zeros(len(x), np.int8), dirs, lighting)
    return _respond(rgb.reshape(size, size, 3), lighting, noise_seed)
