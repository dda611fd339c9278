"""Synthetic University-1652-style benchmark: drone orbits of targets in a procedural town plus
a north-up satellite gallery rendered under a different illumination and sensor response.

Layout written by :func:`write_university1652` (the University-1652 test split)::

    test/query_drone/<id>/image-01.jpeg ... image-NN.jpeg
    test/gallery_satellite/<id>/<id>.jpg
    test/gallery_satellite.csv      tile_id,lat,lon,extent_m (tile centre; see geometry.py)
    test/ground_truth.json          per scene: true tile, target xy/lat/lon, drone poses, K

A scene's id equals the id of its true gallery tile (as in University-1652); ids are a seeded
permutation, so they carry no information about which tiles are true.
"""

from __future__ import annotations

import csv
import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from worker.images import write_image
from worker.synth.geometry import (
    ORIGIN_LATLON,
    OrbitConfig,
    orbit_viewmats,
    pinhole_K,
    xy_to_latlon,
)
from worker.synth.render import (
    DRONE_LIGHTING,
    SATELLITE_LIGHTING,
    Lighting,
    render_perspective,
    render_topdown,
)
from worker.synth.town import Town, TownConfig, make_town, season_shift, years_apart

log = logging.getLogger(__name__)

GROUND_TRUTH_FORMAT = "geoloc-synth-v1"
WORLD_FRAME = "local ENU metres: +x east, +y north, +z up; ground z=0; town centred on (0,0)"


@dataclass(frozen=True)
class SynthConfig:
    scenes: int = 1
    seed: int = 0
    views: int = 54
    size: int = 256  # drone image side, pixels
    sat_size: int | None = None  # satellite tile side; default = size
    distractors: int = 8
    tile_extent_m: float = 240.0
    tile_jitter: float = 0.05  # true tile centre offset from the target, fraction of extent
    target_region: float = 0.6  # targets within this fraction of the urban half-width
    town: TownConfig = field(default_factory=TownConfig)
    orbit: OrbitConfig = field(default_factory=OrbitConfig)
    drone_lighting: Lighting = DRONE_LIGHTING
    satellite_lighting: Lighting = SATELLITE_LIGHTING
    jpeg_quality: int = 92
    satellite_season: float = 0.0  # vegetation shift of the satellite imagery, 0..1
    # Satellite imagery from another year: share of buildings demolished or re-roofed and of
    # the area whose trees are gone (``town.years_apart``), 0..1.
    satellite_changes: float = 0.0
    # "centred": each true tile is cut around its target (offset by ``tile_jitter``), plus
    # ``distractors`` placed at random, as University-1652 is cut. "grid": the whole town cut
    # on a regular grid of ``tile_extent_m`` every ``grid_stride`` x the extent from a random
    # origin, as a user's map is; a scene's true tile is the one whose middle is nearest its
    # target, which lies anywhere in it (``distractors`` and ``tile_jitter`` unused).
    layout: str = "centred"
    grid_stride: float = 1.0

    def __post_init__(self) -> None:
        if self.scenes < 1 or self.views < 2 or self.size < 32 or self.distractors < 0:
            raise ValueError(
                f"need scenes >= 1, views >= 2, size >= 32, distractors >= 0; got {self}"
            )
        if self.layout not in ("centred", "grid") or not 0.1 <= self.grid_stride <= 1.0:
            raise ValueError(f"layout must be centred or grid, grid_stride in 0.1..1; got {self}")


@dataclass
class SynthScene:
    scene_id: str
    target_xyz: np.ndarray  # (3,) world metres
    viewmats: list[np.ndarray]  # world-to-camera 4x4 per view
    K: np.ndarray  # 3x3, shared by all views
    width: int
    height: int
    images: list[np.ndarray]  # uint8 RGB (H, W, 3)


@dataclass
class SynthTile:
    tile_id: str
    center_xy: tuple[float, float]
    extent_m: float
    image: np.ndarray  # uint8 RGB, north-up
    scene_id: str | None  # the scene whose true tile this is, None for distractors


@dataclass
class SynthData:
    config: SynthConfig
    town: Town
    scenes: list[SynthScene]
    tiles: list[SynthTile]


def _pick_targets(town: Town, cfg: SynthConfig, rng: np.random.Generator) -> list[np.ndarray]:
    """Building centres (University-1652 targets are buildings) spread out so true tiles differ."""
    lim = cfg.target_region * town.config.urban_half_m
    cands = [
        np.array([(b["box"][0] + b["box"][1]) / 2, (b["box"][2] + b["box"][3]) / 2])
        for b in town.buildings
    ]
    cands = [c for c in cands if np.all(np.abs(c) <= lim)]
    rng.shuffle(cands)
    out: list[np.ndarray] = []
    # On a grid, targets this far apart can never share their nearest tile.
    sep = max(0.75, np.sqrt(2) * cfg.grid_stride if cfg.layout == "grid" else 0.0)
    for c in cands:
        if all(np.linalg.norm(c - o) >= sep * cfg.tile_extent_m for o in out):
            out.append(c)
        if len(out) == cfg.scenes:
            return [np.array([c[0], c[1], town.ground_at(c[0], c[1])]) for c in out]
    raise ValueError(
        f"town seed {cfg.seed} fits only {len(out)} well-separated targets, {cfg.scenes} asked"
    )


def generate(cfg: SynthConfig) -> SynthData:
    """Build the town and render every drone view and satellite tile, in memory."""
    log.info("synth config: %s", cfg)
    town = make_town(cfg.seed, cfg.town)
    rng = np.random.default_rng([cfg.seed, 1652])
    targets = _pick_targets(town, cfg, rng)
    n_tiles = cfg.scenes + cfg.distractors
    ids = [f"{i + 1:04d}" for i in rng.permutation(n_tiles)]
    orbit = OrbitConfig(**{**asdict(cfg.orbit), "n_views": cfg.views})
    K = pinhole_K(cfg.size, cfg.size, orbit.hfov_deg)
    sat_size = cfg.sat_size or cfg.size
    ext = cfg.tile_extent_m
    sat_town = years_apart(season_shift(town, cfg.satellite_season), cfg.satellite_changes)

    scenes = [_scene(town, cfg, target, s, K, orbit) for s, target in enumerate(targets)]
    if cfg.layout == "grid":
        return SynthData(cfg, town, *_grid_gallery(town, sat_town, cfg, scenes, rng))
    tiles: list[SynthTile] = []
    for s, (target, sc) in enumerate(zip(targets, scenes, strict=True)):
        sc.scene_id = sid = ids[s]
        c = target[:2] + rng.uniform(-1, 1, 2) * cfg.tile_jitter * ext
        img = render_topdown(sat_town, (c[0], c[1]), ext, sat_size, 0.0, cfg.satellite_lighting, s)
        tiles.append(SynthTile(sid, (float(c[0]), float(c[1])), ext, img, sid))

    # Distractors anywhere in the grid (clear of the edge); they may overlap true tiles and each
    # other, as neighbouring University-1652 tiles do, but never sit within half an extent of a
    # target, so the true tile stays the unique best answer.
    xmin, xmax, ymin, ymax = town.extent
    lo, hi = np.array([xmin, ymin]) + ext / 2, np.array([xmax, ymax]) - ext / 2
    d, tries = 0, 0
    while d < cfg.distractors:
        tries += 1
        if tries > 1000 * (cfg.distractors + 1):
            raise ValueError(
                f"cannot place {cfg.distractors} distractor tiles of {ext} m clear of the targets "
                f"in a {town.config.size_m} m town: use a larger town or smaller tiles"
            )
        c = rng.uniform(lo, hi)
        if any(np.max(np.abs(c - t[:2])) < 0.5 * ext for t in targets):
            continue
        tid = ids[cfg.scenes + d]
        img = render_topdown(
            sat_town, (c[0], c[1]), ext, sat_size, 0.0, cfg.satellite_lighting, 100 + d
        )
        tiles.append(SynthTile(tid, (float(c[0]), float(c[1])), ext, img, None))
        d += 1
    return SynthData(cfg, town, scenes, tiles)


def _scene(town: Town, cfg: SynthConfig, target: np.ndarray, s: int, K: np.ndarray,
           orbit: OrbitConfig) -> SynthScene:
    """The drone orbit of one target (its id is set with its tile)."""
    vms = orbit_viewmats(target, orbit)
    images = [
        render_perspective(
            town, vm, K, cfg.size, cfg.size, cfg.drone_lighting, noise_seed=s * 1000 + k
        )
        for k, vm in enumerate(vms)
    ]
    return SynthScene("", target, vms, K, cfg.size, cfg.size, images)


def grid_centres(town: Town, cfg: SynthConfig, rng: np.random.Generator) -> np.ndarray:
    """[N, 2] tile centres of a regular grid over the town from a random origin."""
    ext, step = cfg.tile_extent_m, cfg.grid_stride * cfg.tile_extent_m
    xmin, xmax, ymin, ymax = town.extent
    ox, oy = rng.uniform(0, step, 2)
    xs = np.arange(xmin + ext / 2 + ox, xmax - ext / 2 + 1e-6, step)
    ys = np.arange(ymin + ext / 2 + oy, ymax - ext / 2 + 1e-6, step)
    return np.array([(x, y) for y in ys for x in xs], float)


def _grid_gallery(town: Town, sat_town: Town, cfg: SynthConfig, scenes: list[SynthScene],
                  rng: np.random.Generator) -> tuple[list[SynthScene], list[SynthTile]]:
    """Cut the town on a grid; each scene takes the id of the tile nearest its target."""
    centres = grid_centres(town, cfg, rng)
    ids = [f"{i + 1:04d}" for i in rng.permutation(len(centres))]
    owner: dict[int, str] = {}
    for sc in scenes:
        near = int(np.argmin(np.max(np.abs(centres - sc.target_xyz[:2]), axis=1)))
        if near in owner:
            raise ValueError(f"town seed {cfg.seed}: two targets share grid tile {ids[near]}")
        sc.scene_id = owner[near] = ids[near]
    size = cfg.sat_size or cfg.size
    tiles = [
        SynthTile(ids[i], (float(c[0]), float(c[1])), cfg.tile_extent_m,
                  render_topdown(sat_town, (c[0], c[1]), cfg.tile_extent_m, size, 0.0,
                                 cfg.satellite_lighting, 100 + i),
                  owner.get(i))
        for i, c in enumerate(centres)
    ]
    return scenes, tiles


def extra_distractors(cfg: SynthConfig, n: int) -> list[SynthTile]:
    """``n`` more distractor tiles of the town of ``cfg`` (ids ``x0001``...), clear of its
    targets like the others; the scenes and tiles of :func:`generate` are untouched, so a gallery
    can grow without re-rendering (or renaming) any drone scene. A grid already covers its
    whole town: none."""
    if cfg.layout == "grid":
        return []
    town = make_town(cfg.seed, cfg.town)
    targets = _pick_targets(town, cfg, np.random.default_rng([cfg.seed, 1652]))
    rng = np.random.default_rng([cfg.seed, 1652, 2])
    sat_town = years_apart(season_shift(town, cfg.satellite_season), cfg.satellite_changes)
    ext, size = cfg.tile_extent_m, cfg.sat_size or cfg.size
    xmin, xmax, ymin, ymax = town.extent
    lo, hi = np.array([xmin, ymin]) + ext / 2, np.array([xmax, ymax]) - ext / 2
    out: list[SynthTile] = []
    for _ in range(1000 * (n + 1)):
        if len(out) == n:
            return out
        c = rng.uniform(lo, hi)
        if any(np.max(np.abs(c - t[:2])) < 0.5 * ext for t in targets):
            continue
        img = render_topdown(
            sat_town, (c[0], c[1]), ext, size, 0.0, cfg.satellite_lighting, 5000 + len(out)
        )
        out.append(SynthTile(f"x{len(out) + 1:04d}", (float(c[0]), float(c[1])), ext, img, None))
    raise ValueError(f"cannot place {n} extra distractors clear of the targets")


def ground_truth(data: SynthData) -> dict:
    cfg = data.config
    scenes = {}
    for sc in data.scenes:
        x, y = float(sc.target_xyz[0]), float(sc.target_xyz[1])
        lat, lon = xy_to_latlon(x, y)
        scenes[sc.scene_id] = {
            "tile_id": sc.scene_id,
            "target_xy": [x, y],
            "target_latlon": [lat, lon],
            "ground_z": float(sc.target_xyz[2]),
            "up": [0.0, 0.0, 1.0],
            "camera": {
                "model": "PINHOLE",
                "width": sc.width,
                "height": sc.height,
                "K": sc.K.tolist(),
            },
            "views": [
                {"image": f"image-{k + 1:02d}.jpeg", "viewmat": vm.tolist()}
                for k, vm in enumerate(sc.viewmats)
            ],
        }
    tiles = {}
    for t in data.tiles:
        lat, lon = xy_to_latlon(*t.center_xy)
        tiles[t.tile_id] = {
            "center_xy": list(t.center_xy),
            "lat": lat,
            "lon": lon,
            "extent_m": t.extent_m,
            "yaw_deg": 0.0,
            "size_px": int(t.image.shape[0]),
            "scene_id": t.scene_id,
        }
    return {
        "format": GROUND_TRUTH_FORMAT,
        "frame": WORLD_FRAME,
        "geo": "lat = lat0 + deg(y/R); lon = lon0 + deg(x/(R cos lat0)); R = 6378137 m",
        "origin_latlon": list(ORIGIN_LATLON),
        "seed": cfg.seed,
        "config": json.loads(json.dumps(asdict(cfg))),
        "scenes": scenes,
        "tiles": tiles,
    }


def write_university1652(data: SynthData, out_dir: Path) -> Path:
    """Write ``data`` in the University-1652 test layout under ``out_dir``; returns the
    ground-truth path."""
    root = Path(out_dir) / "test"
    q = int(data.config.jpeg_quality)
    for sc in data.scenes:
        d = root / "query_drone" / sc.scene_id
        d.mkdir(parents=True, exist_ok=True)
        for k, img in enumerate(sc.images):
            _write_jpeg(d / f"image-{k + 1:02d}.jpeg", img, q)
    rows = []
    for t in sorted(data.tiles, key=lambda t: t.tile_id):
        d = root / "gallery_satellite" / t.tile_id
        d.mkdir(parents=True, exist_ok=True)
        _write_jpeg(d / f"{t.tile_id}.jpg", t.image, q)
        lat, lon = xy_to_latlon(*t.center_xy)
        rows.append([t.tile_id, f"{lat:.8f}", f"{lon:.8f}", f"{t.extent_m:.3f}"])
    with open(root / "gallery_satellite.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["tile_id", "lat", "lon", "extent_m"])
        w.writerows(rows)
    gt = root / "ground_truth.json"
    gt.write_text(json.dumps(ground_truth(data), indent=1))
    return gt


def make_dataset(out_dir: Path, cfg: SynthConfig) -> SynthData:
    """Stage function: generate and write; returns the in-memory data too."""
    data = generate(cfg)
    gt = write_university1652(data, out_dir)
    log.info("wrote %d scenes, %d tiles; ground truth %s", len(data.scenes), len(data.tiles), gt)
    return data


def _write_jpeg(path: Path, rgb: np.ndarray, quality: int) -> None:
    if not write_image(path, rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality]):
        raise OSError(f"could not write {path}")
