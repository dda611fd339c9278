"""A synthetic town's satellite view written as a GeoTIFF map, the form a user's map comes in.

The synthetic geo-reference is a local equirectangular plane (``geometry.xy_to_latlon``), linear
in latitude and longitude, so a north-up render over town metres is exactly a north-up raster in
EPSG:4326 with the corners' lat/lon as its bounds.
"""

from __future__ import annotations

from pathlib import Path

from worker.synth.geometry import xy_to_latlon
from worker.synth.render import SATELLITE_LIGHTING, Lighting, render_topdown
from worker.synth.town import Town


def write_town_geotiff(
    town: Town,
    path: Path,
    centre_xy: tuple[float, float],
    side_m: float,
    size_px: int,
    lighting: Lighting = SATELLITE_LIGHTING,
) -> Path:
    """Render ``side_m`` metres of ``town`` around ``centre_xy`` top-down at ``size_px`` and
    write it as an RGB GeoTIFF in WGS 84; returns ``path``."""
    import rasterio
    from rasterio.transform import from_bounds

    rgb = render_topdown(town, centre_xy, side_m, size_px, 0.0, lighting)
    half = side_m / 2
    south, west = xy_to_latlon(centre_xy[0] - half, centre_xy[1] - half)
    north, east = xy_to_latlon(centre_xy[0] + half, centre_xy[1] + half)
    transform = from_bounds(west, south, east, north, size_px, size_px)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with rasterio.open(path, "w", driver="GTiff", width=size_px, height=size_px, count=3,
                       dtype="uint8", crs="EPSG:4326", transform=transform) as dst:
        dst.write(rgb.transpose(2, 0, 1))
    return path
