"""The localization result as GIS data: an RFC 7946 GeoJSON FeatureCollection.

WGS84 longitude/latitude order (RFC 7946 §3.1.1), the fix as a ``Point`` with its
``uncertainty_m``, and each ranked tile that has a geo-reference as a closed ``Polygon`` (its
footprint, corners from :func:`worker.geo.tile_pixel_to_latlon`) with ``rank``, ``score`` and the
verified ``inliers`` of the last iteration. Exterior rings are counter-clockwise (the right-hand
rule of RFC 7946 §3.1.6). Pure: no I/O, no settings.
"""

from __future__ import annotations

import math
from typing import Any

from worker.geo import tile_pixel_to_latlon
from worker.result import LocalizationResult, TileScore

MEDIA_TYPE = "application/geo+json"


def _lon(lon: float) -> float:
    """Longitude wrapped into [-180, 180]."""
    wrapped = (lon + 180.0) % 360.0 - 180.0
    return 180.0 if wrapped == -180.0 and lon > 0 else wrapped


def _position(lat: float, lon: float) -> list[float]:
    if not (math.isfinite(lat) and math.isfinite(lon)) or not -90.0 <= lat <= 90.0:
        raise ValueError(f"not a WGS84 position: lat={lat}, lon={lon}")
    return [round(_lon(lon), 9), round(lat, 9)]  # ~0.1 mm: RFC 7946 §11.2 asks for no more


def ring_area(ring: list[list[float]]) -> float:
    """Signed shoelace area of a closed lon/lat ring: > 0 counter-clockwise."""
    return 0.5 * sum(
        x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(ring[:-1], ring[1:], strict=True)
    )


def tile_footprint(tile: TileScore) -> list[list[float]]:
    """The tile's closed, counter-clockwise exterior ring ([lon, lat] positions)."""
    if tile.lat is None or tile.lon is None or not tile.extent_m:
        raise ValueError(f"tile {tile.tile_id} has no geo-reference")
    # Image corners top-left, bottom-left, bottom-right, top-right: with image up = north that is
    # counter-clockwise on the map; a rotation keeps the orientation.
    corners = [(0, 0), (0, 1), (1, 1), (1, 0)]
    ring = [
        _position(*tile_pixel_to_latlon(
            u, v, 1, 1, tile.lat, tile.lon, tile.extent_m, tile.rotation_deg or 0.0))
        for u, v in corners
    ]
    lons = [p[0] for p in ring]
    if max(lons) - min(lons) > 180.0:
        # RFC 7946 §3.1.9 wants such a polygon cut in two; tiles of a few hundred metres on the
        # antimeridian are rare enough to be left out (and said so) instead.
        raise ValueError(f"tile {tile.tile_id} crosses the antimeridian")
    ring.append(list(ring[0]))
    if ring_area(ring) < 0:  # cannot happen for a proper rotation; kept as the rule's guard
        ring.reverse()
    return ring


def feature_collection(result: LocalizationResult, max_tiles: int = 10) -> dict[str, Any]:
    """RFC 7946 FeatureCollection of the fix and the first ``max_tiles`` ranked tiles that carry
    a geo-reference (see :func:`worker.result.with_tile_geo`)."""
    last = result.iterations[-1] if result.iterations else None
    inliers = last.inliers if last is not None else {}
    accepted = set(last.accepted) if last is not None else set()
    features: list[dict[str, Any]] = []
    omitted: list[dict[str, str]] = []
    if result.location is not None:
        loc = result.location
        features.append({
            "type": "Feature",
            "id": "fix",
            "geometry": {"type": "Point", "coordinates": _position(loc.lat, loc.lon)},
            "properties": {
                "kind": "fix",
                "uncertainty_m": float(loc.uncertainty_m),
                "mode": result.mode,
                "top_tile_id": result.ranking[0].tile_id if result.ranking else None,
            },
        })
    for rank, tile in enumerate(result.ranking, start=1):
        if rank > max_tiles:
            break
        if tile.lat is None or tile.lon is None or not tile.extent_m:
            omitted.append({"tile_id": tile.tile_id, "reason": "no geo-reference"})
            continue
        try:
            ring = tile_footprint(tile)
        except ValueError as exc:
            omitted.append({"tile_id": tile.tile_id, "reason": str(exc)})
            continue
        features.append({
            "type": "Feature",
            "id": f"tile:{tile.tile_id}",
            "geometry": {"type": "Polygon", "coordinates": [ring]},
            "properties": {
                "kind": "tile",
                "tile_id": tile.tile_id,
                "rank": rank,
                "score": float(tile.score),
                "inliers": inliers.get(tile.tile_id),
                "accepted": tile.tile_id in accepted,
                "center": _position(tile.lat, tile.lon),
                "extent_m": float(tile.extent_m),
                "rotation_deg": float(tile.rotation_deg or 0.0),
            },
        })
    out: dict[str, Any] = {"type": "FeatureCollection", "features": features}
    if omitted:
        out["omitted_tiles"] = omitted  # a foreign member (RFC 7946 §6.1)
    return out
