"""Cut a geo-referenced map image into square, overlapping, north-up gallery tiles.

A GPS-denied user's map is one large orthophoto, not tiles cut around each target: tiles of a
given ground extent are cut on a regular grid with a given stride, so a scene may lie anywhere in
a tile or across several. The map's geo-reference here is its corner coordinates (north-up,
WGS 84), as the `wildnav` maps give them, or a GeoTIFF in any CRS, reprojected to WGS 84 first;
each tile keeps its centre, extent and footprint polygon.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from worker.errors import InputError
from worker.geo import distance_m
from worker.images import read_image, write_image


class MapTilingError(InputError):
    """The map or its geo-reference cannot be cut into tiles."""


@dataclass(frozen=True)
class MapImage:
    """A north-up map image and the WGS 84 coordinates of its outer corners."""

    path: Path
    north: float  # latitude of the top edge
    west: float  # longitude of the left edge
    south: float
    east: float

    def metres_per_px(self, width: int, height: int) -> tuple[float, float]:
        mid_lat = (self.north + self.south) / 2
        w_m = distance_m(mid_lat, self.west, mid_lat, self.east)
        h_m = distance_m(self.north, self.west, self.south, self.west)
        return w_m / width, h_m / height


@dataclass(frozen=True)
class MapTile:
    tile_id: str
    image: np.ndarray  # RGB uint8, tile_px x tile_px
    lat: float
    lon: float
    extent_m: float
    footprint: tuple[tuple[float, float], ...]  # (lon, lat) corners, closed ring, CCW from SW


def read_corner_csv(path: Path) -> list[MapImage]:
    """The `wildnav` map list: ``Filename, Top_left_lat, Top_left_lon, Bottom_right_lat,
    Bottom_right_long`` (one header row); files are relative to the CSV's folder."""
    maps = []
    with open(path, newline="") as f:
        rows = list(csv.reader(f, skipinitialspace=True))
    if not rows:
        raise MapTilingError(f"{path}: empty map list")
    for i, row in enumerate(rows[1:], start=2):
        if not row or not row[0].strip():
            continue
        try:
            name = row[0].strip().strip('"')
            n, w, s, e = (float(v) for v in row[1:5])
        except (ValueError, IndexError) as exc:
            raise MapTilingError(f"{path}, row {i}: expected a file name and 4 numbers") from exc
        if not (n > s and e > w):
            raise MapTilingError(f"{path}, row {i}: top-left must lie north-west of bottom-right")
        maps.append(MapImage(path.parent / name, n, w, s, e))
    return maps


def _windows(length: int, win: int, stride: int) -> list[int]:
    if win > length:
        return []
    starts = list(range(0, length - win + 1, stride))
    if starts[-1] != length - win:  # the grid reaches the far edge too
        starts.append(length - win)
    return starts


def cut_map(m: MapImage, extent_m: float, stride_m: float, tile_px: int,
            prefix: str = "") -> Iterator[MapTile]:
    """Tiles of ``extent_m`` every ``stride_m`` over the map image file ``m``."""
    bgr = read_image(m.path)
    if bgr is None:
        raise MapTilingError(f"cannot read map image {m.path}")
    yield from cut_image(np.ascontiguousarray(bgr[..., ::-1]), m, extent_m, stride_m, tile_px,
                         prefix or m.path.stem)


def cut_image(rgb: np.ndarray, bounds: MapImage, extent_m: float, stride_m: float,
              tile_px: int, prefix: str) -> Iterator[MapTile]:
    """Tiles of ``extent_m`` every ``stride_m`` over a north-up RGB map with these outer
    bounds (the last row and column flush with the far edges), each resized to ``tile_px``; a
    map smaller than one tile yields none. Pixels need not be square in metres (a WGS 84 grid
    is not): each window spans ``extent_m`` along both axes."""
    if extent_m <= 0 or stride_m <= 0:
        raise MapTilingError("tile extent and stride must be positive")
    h, w = rgb.shape[:2]
    mx, my = bounds.metres_per_px(w, h)
    win_x, win_y = int(round(extent_m / mx)), int(round(extent_m / my))
    step_x, step_y = max(1, int(round(stride_m / mx))), max(1, int(round(stride_m / my)))
    lat_px = (bounds.north - bounds.south) / h
    lon_px = (bounds.east - bounds.west) / w
    for y0 in _windows(h, win_y, step_y):
        for x0 in _windows(w, win_x, step_x):
            crop = rgb[y0:y0 + win_y, x0:x0 + win_x]
            if not crop.any():  # outside the map's data (a reprojected map's corners)
                continue
            img = cv2.resize(crop, (tile_px, tile_px), interpolation=cv2.INTER_AREA)
            n, s = bounds.north - y0 * lat_px, bounds.north - (y0 + win_y) * lat_px
            wl, el = bounds.west + x0 * lon_px, bounds.west + (x0 + win_x) * lon_px
            ring = ((wl, s), (el, s), (el, n), (wl, n), (wl, s))
            yield MapTile(f"{prefix}_{int(round(extent_m))}m_{y0}_{x0}", np.ascontiguousarray(img),
                          (n + s) / 2, (wl + el) / 2, math.sqrt(win_x * mx * win_y * my), ring)


def read_geotiff(path: Path) -> tuple[np.ndarray, MapImage]:
    """A GeoTIFF (any CRS rasterio reads) as a north-up RGB array on a WGS 84 grid, and its
    bounds. One band is grey; 4 bands drop alpha; 16-bit data are stretched to 8 bits."""
    import rasterio
    from rasterio.errors import RasterioError
    from rasterio.warp import Resampling, calculate_default_transform, reproject

    dst_crs = "EPSG:4326"
    try:
        with rasterio.open(path) as src:
            if src.crs is None:
                raise MapTilingError(f"{path}: no coordinate reference system (not geo-referenced)")
            bands = min(src.count, 3)
            transform, width, height = calculate_default_transform(
                src.crs, dst_crs, src.width, src.height, *src.bounds)
            out = np.zeros((bands, height, width), np.float32)
            for b in range(bands):
                reproject(rasterio.band(src, b + 1), out[b], src_transform=src.transform,
                          src_crs=src.crs, dst_transform=transform, dst_crs=dst_crs,
                          resampling=Resampling.bilinear, dst_nodata=0)
            dtype = src.dtypes[0]
    except RasterioError as exc:
        raise MapTilingError(f"{path}: not a readable GeoTIFF ({exc})") from exc
    if np.dtype(dtype).itemsize > 1:
        hi = float(np.percentile(out[out > 0], 99.5)) if (out > 0).any() else 1.0
        out = out * (255.0 / max(hi, 1e-6))
    rgb = np.clip(out, 0, 255).astype(np.uint8).transpose(1, 2, 0)
    if bands == 1:
        rgb = np.repeat(rgb, 3, axis=2)
    elif bands == 2:
        rgb = np.concatenate([rgb, rgb[..., :1]], axis=2)
    west, north = transform @ (0, 0)
    east, south = transform @ (width, height)
    return np.ascontiguousarray(rgb), MapImage(Path(path), north, west, south, east)


def cut_geotiffs(paths: list[Path], out_dir: Path, extent_m: float, stride_m: float,
                 tile_px: int = 512, progress: Callable[[int], Any] | None = None) -> int:
    """Cut each GeoTIFF into ``out_dir`` (JPEG tiles and their ``tiles.csv``, the ``folder``
    gallery layout); returns the number of tiles. Rows of maps cut earlier are kept."""
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = out_dir / "tiles.csv"
    rows: dict[str, list[Any]] = {}
    if csv_path.is_file():
        with open(csv_path, newline="") as f:
            rows = {r[0]: r for r in list(csv.reader(f))[1:] if r}
    for path in paths:
        rgb, bounds = read_geotiff(path)
        for t in cut_image(rgb, bounds, extent_m, stride_m, tile_px, Path(path).stem):
            if not write_image(out_dir / f"{t.tile_id}.jpg", t.image[..., ::-1],
                               [cv2.IMWRITE_JPEG_QUALITY, 92]):
                raise MapTilingError(f"cannot write tiles into {out_dir}")
            rows[t.tile_id] = [t.tile_id, f"{t.lat:.8f}", f"{t.lon:.8f}", f"{t.extent_m:.3f}"]
            if progress is not None:
                progress(1)
    tmp = csv_path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["tile_id", "lat", "lon", "extent_m"])
        w.writerows(rows.values())
    tmp.replace(csv_path)
    return len(rows)
