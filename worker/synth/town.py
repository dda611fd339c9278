"""A procedural 2.5-D town: heightfield + albedo + per-building facades, in world metres.

World frame (used by every synth module and the ground truth): local ENU, +x east, +y north,
+z up, ground at z = 0, the town centred on (0, 0). Grids are indexed ``[row, col]`` with
``row = floor((y - y0) / cell)`` (row 0 is the southern edge) and ``col = floor((x - x0) / cell)``.

Everything is drawn from one ``numpy.random.Generator`` seeded by ``seed``, so a town is a pure
function of ``(seed, TownConfig)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from worker.synth import town_paint as paint


@dataclass(frozen=True)
class TownConfig:
    size_m: float = 1024.0  # side of the square grid
    cell_m: float = 0.5  # grid resolution; drone/satellite views sample it bilinearly
    urban_half_m: float = 330.0  # built-up square half-width; fields and scattered trees beyond
    block_m: tuple[float, float] = (70.0, 115.0)  # spacing of the road grid
    road_width_m: tuple[float, float] = (8.0, 14.0)
    building_height_m: tuple[float, float] = (5.0, 42.0)
    lot_m: float = 34.0  # blocks are split until lots are smaller than this
    tree_density: float = 0.35  # trees per 100 m^2 of park
    # Texture statistics (the benchmark suite's knobs; defaults give the original towns).
    ground_noise: float = 0.22  # amplitude of the 1-8 m tone noise on the ground albedo
    grain: float = 0.0  # extra per-cell noise (fine noisy grass), amplitude
    roof_colors: int = 7  # roof palette entries used; 1-2 = repeated roofs
    landmarks: bool = True  # rooftop units, parapet rims, road and parking markings
    # Terrain: smooth hills of ± relief_m about their mean (0: flat ground at z = 0) with
    # features of about relief_scale_m; buildings stand level on the ground at their centre.
    relief_m: float = 0.0
    relief_scale_m: float = 300.0


@dataclass
class Town:
    """Immutable-by-convention arrays of one generated town (see module docstring for frames)."""

    seed: int
    config: TownConfig
    x0: float  # world x of the grid's west edge
    y0: float  # world y of the grid's south edge
    cell: float
    height: np.ndarray  # (ny, nx) float32, metres above ground
    albedo: np.ndarray  # (ny, nx, 3) float32 0..1, top surfaces (ground, roofs, canopy)
    normal: np.ndarray  # (ny, nx, 3) float32 unit normals of top surfaces
    building_id: np.ndarray  # (ny, nx) int32, -1 where no building
    facade: np.ndarray  # (n_buildings, 3) float32 wall colour per building
    buildings: list[dict] = field(default_factory=list)  # footprint boxes, heights (metadata)
    terrain: np.ndarray | None = None  # (ny, nx) ground height; None: flat at z = 0

    def ground_at(self, x: float, y: float) -> float:
        """Height of the bare ground (under buildings and trees) at world (x, y)."""
        if self.terrain is None:
            return 0.0
        ny, nx = self.terrain.shape
        c = int(np.clip(np.floor((x - self.x0) / self.cell), 0, nx - 1))
        r = int(np.clip(np.floor((y - self.y0) / self.cell), 0, ny - 1))
        return float(self.terrain[r, c])

    @property
    def hmax(self) -> float:
        return float(self.height.max())

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) of the grid in world metres."""
        ny, nx = self.height.shape
        return self.x0, self.x0 + nx * self.cell, self.y0, self.y0 + ny * self.cell

    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Nearest-cell height (0 outside the grid), the same lookup the ray marcher uses."""
        ny, nx = self.height.shape
        c = np.floor((np.asarray(x) - self.x0) / self.cell).astype(np.int64)
        r = np.floor((np.asarray(y) - self.y0) / self.cell).astype(np.int64)
        inside = (c >= 0) & (c < nx) & (r >= 0) & (r < ny)
        out = np.zeros(np.shape(c), np.float32)
        out[inside] = self.height[r[inside], c[inside]]
        return out


def make_town(seed: int, config: TownConfig | None = None) -> Town:
    """Generate the town for ``seed`` (deterministic)."""
    cfg = config or TownConfig()
    c = paint.ground(np.random.default_rng(seed), cfg)
    paint.fields(c)
    xs, ys, widths_x, widths_y = paint.roads(c)
    for i in range(len(xs) - 1):
        for j in range(len(ys) - 1):
            paint.block(c, (xs[i] + widths_x[i] / 2 + 3.0, xs[i + 1] - widths_x[i + 1] / 2 - 3.0,
                       ys[j] + widths_y[j] / 2 + 3.0, ys[j + 1] - widths_y[j + 1] / 2 - 3.0))
    paint.trees(c)
    terrain = paint.relief(c, seed) if cfg.relief_m > 0 else None
    if cfg.grain > 0:  # drawn last so towns without grain keep their exact draws
        c.albedo *= (1.0 + cfg.grain * c.rng.standard_normal((c.n, c.n)).astype(np.float32)
                     )[..., None]
    return Town(
        seed=seed,
        config=cfg,
        x0=float(c.x0),
        y0=float(c.x0),
        cell=cfg.cell_m,
        height=np.ascontiguousarray(c.height, np.float32),
        albedo=np.ascontiguousarray(np.clip(c.albedo, 0, 1), np.float32),
        normal=np.ascontiguousarray(paint.normals(c.height, cfg.cell_m), np.float32),
        building_id=c.bid,
        facade=np.array(c.facades, np.float32).reshape(-1, 3),
        buildings=c.buildings,
        terrain=terrain,
    )


def season_shift(town: Town, amount: float) -> Town:
    """The same town in another season: vegetation (greenish, not a building) fades towards dry
    straw by ``amount`` in [0, 1]; geometry, roofs and roads stay. Satellite archives are often
    years and seasons away from the drone flight."""
    if amount <= 0:
        return town
    a = town.albedo
    veg = (a[..., 1] > a[..., 0] * 1.05) & (a[..., 1] > a[..., 2] * 1.1) & (town.building_id < 0)
    lum = a.mean(axis=-1, keepdims=True)
    straw = np.clip(lum * np.array([1.55, 1.3, 0.75], np.float32) + 0.06, 0, 1)
    shifted = np.where(veg[..., None], (1 - amount) * a + amount * straw, a)
    return replace(town, albedo=np.ascontiguousarray(shifted, np.float32))


def years_apart(town: Town, amount: float, seed: int = 0) -> Town:
    """The same town some years earlier or later, as a satellite archive shows it: of the
    buildings, ``amount`` / 2 are a bare construction site (soil, no height) and ``amount`` / 2
    have a new roof colour; trees are cleared over about ``amount`` of the area; roads stay.
    ``amount`` in [0, 1]; 0 returns ``town``."""
    if amount <= 0:
        return town
    rng = np.random.default_rng([town.seed, seed, 1999])
    n = len(town.buildings)
    fate = rng.random(n)
    bid = town.building_id
    height, albedo = town.height.copy(), town.albedo.copy()
    ground = (town.terrain if town.terrain is not None
              else np.zeros_like(town.height))  # fmt: skip
    ids = np.array([b["id"] for b in town.buildings], np.int64)
    lookup = np.zeros(int(ids.max(initial=0)) + 2, np.int8)  # 1 demolished, 2 re-roofed
    lookup[ids[fate < amount / 2]] = 1
    lookup[ids[(fate >= amount / 2) & (fate < amount)]] = 2
    kind = np.where(bid >= 0, lookup[np.clip(bid, 0, None)], 0)
    site = kind == 1
    ny, nx = bid.shape
    grit = 1.0 + 0.25 * rng.standard_normal((ny, nx)).astype(np.float32)
    height[site] = ground[site]
    albedo[site] = np.clip(paint.SOIL * 1.15 * grit[site, None], 0, 1)
    tint = rng.uniform(0.55, 1.5, (int(ids.max(initial=0)) + 2, 3)).astype(np.float32)
    roof = kind == 2
    albedo[roof] = np.clip(albedo[roof] * tint[bid[roof]], 0, 1)
    # Trees (vegetation standing above the ground, not a building) cleared in random patches.
    patches = cv2.resize(rng.standard_normal((max(2, ny // 160), max(2, nx // 160))),
                         (nx, ny), interpolation=cv2.INTER_CUBIC)
    cleared = (patches < np.quantile(patches, amount)) & (bid < 0) & (height > ground + 1.0)
    height[cleared] = ground[cleared]
    albedo[cleared] = np.clip(albedo[cleared] * np.array([1.6, 1.35, 1.3], np.float32), 0, 1)
    new_bid = np.where(site, -1, bid).astype(np.int32)
    return replace(town, height=np.ascontiguousarray(height, np.float32),
                   albedo=np.ascontiguousarray(albedo, np.float32),
                   normal=np.ascontiguousarray(paint.normals(height, town.cell), np.float32),
                   building_id=new_bid)
