"""Geodesy for tiles of a few hundred metres: a local tangent plane around a reference point.

At these extents the flat-earth error is far below a pixel of a satellite tile (< 1 cm at 1 km), so
a spherical east-north approximation is enough and needs no projection library.
"""

from __future__ import annotations

import math

EARTH_RADIUS_M = 6_378_137.0  # WGS84 equatorial radius


def offset_to_latlon(
    lat0: float, lon0: float, east_m: float, north_m: float
) -> tuple[float, float]:
    lat = lat0 + math.degrees(north_m / EARTH_RADIUS_M)
    lon = lon0 + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    return lat, lon


def latlon_to_offset(lat0: float, lon0: float, lat: float, lon: float) -> tuple[float, float]:
    north = math.radians(lat - lat0) * EARTH_RADIUS_M
    east = math.radians(lon - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
    return east, north


def distance_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Great-circle (haversine) distance."""
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    h = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * EARTH_RADIUS_M * math.asin(min(1.0, math.sqrt(h)))


def tile_pixel_to_latlon(
    u: float,
    v: float,
    width: int,
    height: int,
    center_lat: float,
    center_lon: float,
    extent_m: float,
    rotation_deg: float = 0.0,
) -> tuple[float, float]:
    """A pixel of a geo-referenced tile (centre lat/lon, side ``extent_m``) to lat/lon.

    ``rotation_deg`` (the gallery CSV's ``rotation`` column) is the one definition of the tile
    rotation sign in this code base: degrees counter-clockwise from north-up, seen from above.
    At 0 (the usual north-up satellite tile) image right is east and image up is north; at +90
    image up points west and image right points north. The synthetic tiles of
    :func:`worker.synth.render.topdown_grid` use the same sign for ``yaw_deg``
    (``tests/ui/test_geojson.py`` pins both).
    """
    x = (u - width / 2.0) * extent_m / width
    y = -(v - height / 2.0) * extent_m / height
    r = math.radians(rotation_deg)
    east = math.cos(r) * x - math.sin(r) * y
    north = math.sin(r) * x + math.cos(r) * y
    return offset_to_latlon(center_lat, center_lon, east, north)
