"""How ``make_town`` paints a town: the albedo palettes, the noise, and one painter per layer
(ground, fields, roads, blocks and buildings, trees, relief), each drawing from the canvas's one
generator in a fixed order (see :mod:`worker.synth.town` for the frames)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:
    from worker.synth.town import TownConfig

# Albedo palettes (linear-ish RGB in 0..1).
_GRASS = np.array([0.22, 0.38, 0.14], np.float32)
_DRY_GRASS = np.array([0.45, 0.45, 0.22], np.float32)
SOIL = np.array([0.42, 0.32, 0.22], np.float32)
_ASPHALT = np.array([0.22, 0.22, 0.23], np.float32)
_SIDEWALK = np.array([0.58, 0.56, 0.52], np.float32)
_MARKING = np.array([0.92, 0.92, 0.88], np.float32)
_TREE = np.array([0.10, 0.25, 0.08], np.float32)
_ROOFS = np.array(
    [
        [0.55, 0.55, 0.55],  # concrete
        [0.62, 0.28, 0.20],  # terracotta tiles
        [0.40, 0.30, 0.25],  # brown tiles
        [0.30, 0.35, 0.45],  # slate
        [0.75, 0.74, 0.70],  # white membrane
        [0.35, 0.38, 0.35],  # tar and gravel
        [0.50, 0.42, 0.30],  # weathered wood
    ],
    np.float32,
)
_FACADES = np.array(
    [
        [0.80, 0.76, 0.68],  # render, cream
        [0.70, 0.45, 0.35],  # brick
        [0.60, 0.62, 0.65],  # grey cladding
        [0.85, 0.82, 0.75],  # whitewash
        [0.55, 0.50, 0.45],  # stone
        [0.75, 0.68, 0.50],  # sandstone
    ],
    np.float32,
)


def _fbm(rng: np.random.Generator, n: int, cell: float, scales_m: list[float]) -> np.ndarray:
    """Multi-octave value noise on an n x n grid, ~unit variance; octaves at the given scales
    so SIFT finds blobs at several sizes."""
    out = np.zeros((n, n), np.float32)
    total = 0.0
    for s in scales_m:
        k = max(2, int(np.ceil(n * cell / s)) + 1)
        small = rng.standard_normal((k, k)).astype(np.float32)
        w = s**0.5  # coarse octaves dominate, fine ones still visible
        out += w * cv2.resize(small, (n, n), interpolation=cv2.INTER_CUBIC)
        total += w * w
    return out / np.sqrt(total)


def _smoothstep(a: float, b: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - a) / (b - a), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _road_lines(rng: np.random.Generator, lo: float, hi: float, cfg: TownConfig) -> list[float]:
    out, p = [], lo
    while p < hi:
        out.append(p)
        p += rng.uniform(*cfg.block_m)
    return out


def _split_lots(
    rng: np.random.Generator, box: tuple[float, float, float, float], max_side: float
) -> list[tuple[float, float, float, float]]:
    x0, x1, y0, y1 = box
    w, h = x1 - x0, y1 - y0
    if max(w, h) <= max_side:
        return [box]
    f = rng.uniform(0.35, 0.65)
    if w >= h:
        xm = x0 + f * w
        return _split_lots(rng, (x0, xm, y0, y1), max_side) + _split_lots(
            rng, (xm, x1, y0, y1), max_side
        )
    ym = y0 + f * h
    return _split_lots(rng, (x0, x1, y0, ym), max_side) + _split_lots(
        rng, (x0, x1, ym, y1), max_side
    )


@dataclass
class Canvas:
    """The town's grids while ``make_town`` paints them, and the draws they come from (one
    generator, consumed in a fixed order: the same seed gives the same town)."""

    rng: np.random.Generator
    cfg: TownConfig
    n: int
    x0: float
    X: np.ndarray  # X[row, col] = x of the cell centre
    Y: np.ndarray
    tone: np.ndarray  # fine 1-8 m noise, texturing every surface
    albedo: np.ndarray
    height: np.ndarray
    bid: np.ndarray
    facades: list[np.ndarray] = field(default_factory=list)
    buildings: list[dict] = field(default_factory=list)
    trees: list[tuple[float, float, float, float]] = field(default_factory=list)  # x, y, r, h

    def idx(self, v: float) -> int:
        """Grid index of coordinate ``v`` (rows and columns share the origin)."""
        return int(np.clip(np.floor((v - self.x0) / self.cfg.cell_m), 0, self.n))


def relief(c: Canvas, seed: int) -> np.ndarray:
    """Raise everything onto smooth hills (own generator: flat towns keep their draws). The
    ground spans 0..2 relief_m, so the ray marcher's "z = 0 is always below" still holds; a
    building sits level at the ground height of its centre. Returns the bare ground."""
    cfg = c.cfg
    rng = np.random.default_rng([seed, 4040])
    s = cfg.relief_scale_m
    hills = _fbm(rng, c.n, cfg.cell_m, [2.0 * s, s, 0.5 * s])
    hills = (hills - hills.min()) / max(float(np.ptp(hills)), 1e-6)  # 0..1
    ground = (2.0 * cfg.relief_m * hills).astype(np.float32)
    if c.buildings:
        def at(v: float) -> int:
            return min(c.idx(v), c.n - 1)

        centre = np.array([ground[at((b["box"][2] + b["box"][3]) / 2),
                                  at((b["box"][0] + b["box"][1]) / 2)] for b in c.buildings],
                          np.float32)
        ids = np.array([b["id"] for b in c.buildings])
        lookup = np.zeros(int(ids.max()) + 1, np.float32)
        lookup[ids] = centre
        base = np.where(c.bid >= 0, lookup[np.clip(c.bid, 0, None)], ground)
    else:
        base = ground
    c.height += base
    return ground


def ground(rng: np.random.Generator, cfg: TownConfig) -> Canvas:
    """Grass/soil mix driven by coarse noise, textured by finer octaves; flat, no buildings."""
    cell = cfg.cell_m
    n = int(round(cfg.size_m / cell))
    x0 = -n * cell / 2
    coords = x0 + (np.arange(n, dtype=np.float32) + 0.5) * cell
    X, Y = np.meshgrid(coords, coords)
    mix = _fbm(rng, n, cell, [96.0, 40.0, 16.0])
    tone = _fbm(rng, n, cell, [8.0, 3.0, 1.0])
    dry = _smoothstep(-0.2, 0.8, _fbm(rng, n, cell, [60.0, 20.0]))
    grass = _GRASS * (1 - dry[..., None]) + _DRY_GRASS * dry[..., None]
    soil_w = _smoothstep(0.4, 1.2, mix)[..., None]
    albedo = grass * (1 - soil_w) + SOIL * soil_w
    albedo *= (1.0 + cfg.ground_noise * tone)[..., None]
    return Canvas(rng, cfg, n, x0, X, Y, tone, albedo, np.zeros((n, n), np.float32),
                   np.full((n, n), -1, np.int32))


def fields(c: Canvas) -> None:
    """Fields outside the town: rectangles of crops with row stripes of random orientation."""
    cfg, rng, X, Y = c.cfg, c.rng, c.X, c.Y
    outside = (np.abs(X) > cfg.urban_half_m) | (np.abs(Y) > cfg.urban_half_m)
    for _ in range(int(cfg.size_m**2 / 9000)):
        cx, cy = rng.uniform(c.x0, -c.x0, 2)
        if abs(cx) < cfg.urban_half_m and abs(cy) < cfg.urban_half_m:
            continue
        hw, hh = rng.uniform(25, 70, 2)
        r0, r1, c0, c1 = c.idx(cy - hh), c.idx(cy + hh), c.idx(cx - hw), c.idx(cx + hw)
        ang = rng.uniform(0, np.pi)
        period = rng.uniform(2.0, 5.0)
        phase = np.cos(ang) * X[r0:r1, c0:c1] + np.sin(ang) * Y[r0:r1, c0:c1]
        stripes = 0.85 + 0.15 * np.cos(2 * np.pi * phase / period)
        crop = np.clip(
            rng.choice([_GRASS, _DRY_GRASS, SOIL]) * rng.uniform(0.8, 1.25, 3), 0, 1
        ).astype(np.float32)
        m = outside[r0:r1, c0:c1, None]
        patch = crop * stripes[..., None] * (1.0 + 0.15 * c.tone[r0:r1, c0:c1, None])
        c.albedo[r0:r1, c0:c1] = np.where(m, patch, c.albedo[r0:r1, c0:c1])


def roads(c: Canvas) -> tuple[list[float], list[float], np.ndarray, np.ndarray]:
    """The road grid inside the urban square, with sidewalks and dashed centre markings; the
    road positions and widths along x and y."""
    cfg, rng, albedo, tone = c.cfg, c.rng, c.albedo, c.tone
    half = cfg.urban_half_m
    xs = _road_lines(rng, -half, half, cfg)
    ys = _road_lines(rng, -half, half, cfg)
    widths_x = rng.uniform(*cfg.road_width_m, len(xs))
    widths_y = rng.uniform(*cfg.road_width_m, len(ys))
    asphalt = _ASPHALT * (1.0 + 0.25 * tone[..., None])
    for vertical, lines, widths in ((True, xs, widths_x), (False, ys, widths_y)):
        for p, w in zip(lines, widths, strict=True):
            lo, hi = c.idx(-half), c.idx(half)
            a, b = c.idx(p - w / 2 - 2.5), c.idx(p + w / 2 + 2.5)
            ra, rb = c.idx(p - w / 2), c.idx(p + w / 2)
            m0, m1 = c.idx(p - 0.15), c.idx(p + 0.15) + 1
            if vertical:
                albedo[lo:hi, a:b] = _SIDEWALK * (1.0 + 0.1 * tone[lo:hi, a:b, None])
                albedo[lo:hi, ra:rb] = asphalt[lo:hi, ra:rb]
                dash = (np.floor(c.Y[lo:hi, 0] / 3.0) % 3 == 0)[:, None, None] & cfg.landmarks
                albedo[lo:hi, m0:m1] = np.where(dash, _MARKING, albedo[lo:hi, m0:m1])
            else:
                albedo[a:b, lo:hi] = _SIDEWALK * (1.0 + 0.1 * tone[a:b, lo:hi, None])
                albedo[ra:rb, lo:hi] = asphalt[ra:rb, lo:hi]
                dash = (np.floor(c.X[0, lo:hi] / 3.0) % 3 == 0)[None, :, None] & cfg.landmarks
                albedo[m0:m1, lo:hi] = np.where(dash, _MARKING, albedo[m0:m1, lo:hi])
    return xs, ys, widths_x, widths_y


def block(c: Canvas, box: tuple[float, float, float, float]) -> None:
    """One block between roads: a park (trees), a parking lot, or lots of buildings."""
    bx0, bx1, by0, by1 = box
    if bx1 - bx0 < 10 or by1 - by0 < 10:
        return
    rng = c.rng
    kind = rng.choice(["buildings", "park", "parking"], p=[0.72, 0.16, 0.12])
    if kind == "park":
        area = (bx1 - bx0) * (by1 - by0)
        for _ in range(rng.poisson(c.cfg.tree_density * area / 100)):
            c.trees.append(
                (rng.uniform(bx0, bx1), rng.uniform(by0, by1), rng.uniform(2, 5.5),
                 rng.uniform(5, 13))
            )
        return
    if kind == "parking":
        r0, r1, c0, c1 = c.idx(by0), c.idx(by1), c.idx(bx0), c.idx(bx1)
        lot = _ASPHALT * 1.35 * (1.0 + 0.2 * c.tone[r0:r1, c0:c1, None])
        stall = (np.mod(c.X[r0:r1, c0:c1], 2.7) < 0.2) & (
            np.mod(c.Y[r0:r1, c0:c1] - by0, 12.0) < 5.0
        ) & c.cfg.landmarks
        c.albedo[r0:r1, c0:c1] = np.where(stall[..., None], _MARKING, lot)
        return
    centrality = 1.0 - 0.6 * np.hypot((bx0 + bx1) / 2, (by0 + by1) / 2) / c.cfg.urban_half_m
    for lx0, lx1, ly0, ly1 in _split_lots(rng, box, c.cfg.lot_m):
        if rng.random() < 0.12:
            c.trees.append(
                ((lx0 + lx1) / 2, (ly0 + ly1) / 2, rng.uniform(2, 4.5), rng.uniform(5, 10))
            )
            continue
        inset = rng.uniform(1.0, 4.0, 4)
        fx0, fx1, fy0, fy1 = lx0 + inset[0], lx1 - inset[1], ly0 + inset[2], ly1 - inset[3]
        if fx1 - fx0 < 6 or fy1 - fy0 < 6:
            continue
        _building(c, (fx0, fx1, fy0, fy1), centrality)


def _building(c: Canvas, box: tuple[float, float, float, float], centrality: float) -> None:
    """A building on footprint ``box`` (maybe L-shaped): flat roof with parapet and rooftop
    units, or a gable; taller towards the town centre."""
    rng, cfg = c.rng, c.cfg
    fx0, fx1, fy0, fy1 = box
    lo, hi = cfg.building_height_m
    h = float(np.clip(lo + rng.gamma(2.0, 5.0) * (0.5 + centrality), lo, hi))
    b = len(c.facades)
    c.facades.append(np.clip(_FACADES[rng.integers(len(_FACADES))]
                             * rng.uniform(0.85, 1.15, 3), 0, 1).astype(np.float32))
    r0, r1, c0, c1 = c.idx(fy0), c.idx(fy1), c.idx(fx0), c.idx(fx1)
    foot = np.ones((r1 - r0, c1 - c0), bool)
    if rng.random() < 0.35:  # L-shape: cut one corner
        cr, cc = int(foot.shape[0] * rng.uniform(0.35, 0.6)), int(
            foot.shape[1] * rng.uniform(0.35, 0.6)
        )
        sr = slice(0, cr) if rng.random() < 0.5 else slice(foot.shape[0] - cr, None)
        sc = slice(0, cc) if rng.random() < 0.5 else slice(foot.shape[1] - cc, None)
        foot[sr, sc] = False
    roof = np.full(foot.shape, h, np.float32)
    gable = h < 14 and rng.random() < 0.5
    if gable:  # ridge along the longer side
        along_x = foot.shape[1] >= foot.shape[0]
        m = foot.shape[0] if along_x else foot.shape[1]
        d = np.abs(np.arange(m) - (m - 1) / 2) / max(1.0, m / 2)
        ridge = rng.uniform(2.0, 4.0) * (1 - d)
        roof = roof + (ridge[:, None] if along_x else ridge[None, :]).astype(np.float32)
    palette = _ROOFS[: max(1, min(cfg.roof_colors, len(_ROOFS)))]
    rc = palette[rng.integers(len(palette))] * rng.uniform(0.85, 1.15, 3)
    rtex = 1.0 + 0.18 * c.tone[r0:r1, c0:c1, None]
    roof_alb = np.clip(rc * rtex, 0, 1).astype(np.float32)
    if not gable and cfg.landmarks:
        _rooftop_landmarks(c, foot, roof, roof_alb, rc)
    sub = (slice(r0, r1), slice(c0, c1))
    c.height[sub] = np.where(foot, roof, c.height[sub])
    c.albedo[sub] = np.where(foot[..., None], roof_alb, c.albedo[sub])
    c.bid[sub] = np.where(foot, b, c.bid[sub])
    c.buildings.append(
        {"id": b, "box": [float(fx0), float(fx1), float(fy0), float(fy1)], "height": h}
    )


def _rooftop_landmarks(c: Canvas, foot: np.ndarray, roof: np.ndarray, roof_alb: np.ndarray,
                       rc: np.ndarray) -> None:
    """Parapet rim and rooftop units on a flat roof: strong, unique corners for SIFT."""
    rng = c.rng
    rim = np.zeros(foot.shape, bool)
    k = max(1, int(0.6 / c.cfg.cell_m))
    rim[:k], rim[-k:], rim[:, :k], rim[:, -k:] = True, True, True, True
    roof_alb[rim] = np.clip(rc * 1.3, 0, 1)
    for _ in range(rng.integers(0, 5)):
        uh, uw = rng.integers(2, 8, 2)
        if foot.shape[0] <= uh + 2 * k or foot.shape[1] <= uw + 2 * k:
            continue
        ur = rng.integers(k, foot.shape[0] - uh - k)
        uc = rng.integers(k, foot.shape[1] - uw - k)
        roof[ur:ur + uh, uc:uc + uw] += rng.uniform(1.0, 2.5)
        roof_alb[ur:ur + uh, uc:uc + uw] = rng.uniform(0.5, 0.9)


def trees(c: Canvas) -> None:
    """Scattered trees in the fields, then every tree's crown (parks, lots, fields) where no
    building stands."""
    rng, x0, half = c.rng, c.x0, c.cfg.urban_half_m
    for _ in range(int(c.cfg.size_m**2 / 2500)):
        x, y = rng.uniform(x0 + 5, -x0 - 5, 2)
        if abs(x) < half and abs(y) < half:
            continue
        c.trees.append((x, y, rng.uniform(2.5, 6.0), rng.uniform(6, 14)))
    for t_x, t_y, rad, th in c.trees:
        r0, r1 = c.idx(t_y - rad), c.idx(t_y + rad) + 1
        c0, c1 = c.idx(t_x - rad), c.idx(t_x + rad) + 1
        d2 = ((c.X[r0:r1, c0:c1] - t_x) ** 2 + (c.Y[r0:r1, c0:c1] - t_y) ** 2) / rad**2
        crown = np.where(d2 < 1, th * (0.55 + 0.45 * np.sqrt(np.clip(1 - d2, 0, 1))), 0)
        crown = crown.astype(np.float32)
        free = c.bid[r0:r1, c0:c1] < 0
        grow = free & (crown > c.height[r0:r1, c0:c1])
        tint = _TREE * rng.uniform(0.75, 1.35) * (1.0 + 0.3 * c.tone[r0:r1, c0:c1, None])
        c.height[r0:r1, c0:c1] = np.where(grow, crown, c.height[r0:r1, c0:c1])
        c.albedo[r0:r1, c0:c1] = np.where(grow[..., None], tint, c.albedo[r0:r1, c0:c1])


def normals(height: np.ndarray, cell: float) -> np.ndarray:
    """Top-surface normals from height gradients, except across building walls (vertical
    there)."""
    gy, gx = np.gradient(height, cell)
    steep = (np.abs(gx) > 3) | (np.abs(gy) > 3)
    gx[steep] = 0
    gy[steep] = 0
    normal = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    return normal
