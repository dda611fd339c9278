"""Cut a geo-referenced map image into square, overlapping, north-up gallery tiles.

A GPS-denied user's map is one large orthophoto, not tiles cut around each target: tiles of a
given ground extent are cut on a regular grid with a given stride, so a scene may lie anywhere in
a tile or across several. The map's geo-reference here is its corner coordinates (north-up,
WGS 84), as the `wildnav` maps and most exported orthophotos give them; each tile keeps its centre,
extent and footprint polygon.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from worker.errors import InputError
from worker.geo import distance_m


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
    """Tiles of ``extent_m`` every ``stride_m`` over ``m`` (the last row and column flush with the
    far edges), each resized to ``tile_px``; a map smaller than one tile yields none."""
    if extent_m <= 0 or stride_m <= 0:
        raise MapTilingError("tile extent and stride must be positive")
    bgr = cv2.imread(str(m.path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise MapTilingError(f"cannot read map image {m.path}")
    h, w = bgr.shape[:2]
    mx, my = m.metres_per_px(w, h)
    win = int(round(extent_m / math.sqrt(mx * my)))
    step = max(1, int(round(stride_m / math.sqrt(mx * my))))
    lat_px = (m.north - m.south) / h
    lon_px = (m.east - m.west) / w
    stem = prefix or m.path.stem
    for y0 in _windows(h, win, step):
        for x0 in _windows(w, win, step):
            crop = bgr[y0:y0 + win, x0:x0 + win]
            img = cv2.resize(crop, (tile_px, tile_px), interpolation=cv2.INTER_AREA)
            lat = m.north - (y0 + win / 2) * lat_px
            lon = m.west + (x0 + win / 2) * lon_px
            n, s = m.north - y0 * lat_px, m.north - (y0 + win) * lat_px
            wl, el = m.west + x0 * lon_px, m.west + (x0 + win) * lon_px
            ring = ((wl, s), (el, s), (el, n), (wl, n), (wl, s))
            yield MapTile(f"{stem}_{int(round(extent_m))}m_{y0}_{x0}",
                          np.ascontiguousarray(img[..., ::-1]), lat, lon,
                          win * math.sqrt(mx * my), ring)
