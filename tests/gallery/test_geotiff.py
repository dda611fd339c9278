"""A GeoTIFF map (projected CRS) becomes a gallery of overlapping grid tiles with one command."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from service.cli import cli
from service.config import get_settings
from service.jobs.gallery import open_gallery
from worker.gallery.map_tiles import MapTilingError, cut_geotiffs, read_geotiff
from worker.geo import distance_m

UTM33 = "EPSG:32633"
ORIGIN = (500_000.0, 5_300_000.0)  # easting, northing of the top-left corner (~47.8 N, 15 E)
GSD = 0.5  # metres per pixel


def _write_map(path: Path, width: int = 640, height: int = 480, crs: str | None = UTM33) -> None:
    import rasterio
    from rasterio.transform import from_origin

    rng = np.random.default_rng(0)
    small = rng.integers(0, 255, (3, height // 16, width // 16)).astype(np.uint8)
    data = np.kron(small, np.ones((1, 16, 16), np.uint8))
    with rasterio.open(path, "w", driver="GTiff", width=width, height=height, count=3,
                       dtype="uint8", crs=crs,
                       transform=from_origin(ORIGIN[0], ORIGIN[1], GSD, GSD)) as dst:
        dst.write(data)


def _latlon(e: float, n: float) -> tuple[float, float]:
    from rasterio.warp import transform

    lon, lat = transform(UTM33, "EPSG:4326", [e], [n])
    return lat[0], lon[0]


def test_geotiff_is_reprojected_and_cut_on_a_grid(tmp_path: Path) -> None:
    _write_map(tmp_path / "map.tif")
    rgb, bounds = read_geotiff(tmp_path / "map.tif")
    assert rgb.dtype == np.uint8 and rgb.shape[2] == 3 and rgb.any()
    nw = _latlon(*ORIGIN)
    assert distance_m(bounds.north, bounds.west, *nw) < 5.0
    n = cut_geotiffs([tmp_path / "map.tif"], tmp_path / "tiles", 100.0, 50.0, 128)
    # 320 m x 240 m of data; the WGS 84 grid around a rotated UTM square is a little larger
    assert 16 <= n <= 40
    rows = (tmp_path / "tiles" / "tiles.csv").read_text().splitlines()
    assert rows[0] == "tile_id,lat,lon,extent_m" and len(rows) == n + 1
    extents = [float(r.split(",")[3]) for r in rows[1:]]
    assert all(abs(e - 100.0) < 2.0 for e in extents)
    # every centre lies over the map, and neighbours are about a stride apart
    centre = _latlon(ORIGIN[0] + 160, ORIGIN[1] - 120)
    lat_lon = [(float(r.split(",")[1]), float(r.split(",")[2])) for r in rows[1:]]
    assert max(distance_m(*c, *centre) for c in lat_lon) < 200.0
    steps = sorted({round(distance_m(*lat_lon[0], *c)) for c in lat_lon[1:]})
    assert 45 <= steps[0] <= 55
    assert len(list((tmp_path / "tiles").glob("*.jpg"))) == n


def test_index_gallery_takes_geotiffs(tmp_path: Path) -> None:
    _write_map(tmp_path / "a.tif")
    _write_map(tmp_path / "b.tiff", 400, 400)
    get_settings.cache_clear()
    r = CliRunner().invoke(cli, ["index-gallery", str(tmp_path / "a.tif"), str(tmp_path / "b.tiff"),
                                 "--tile-extent-m", "120", "--tile-px", "96"])
    assert r.exit_code == 0, r.output + str(r.exception)
    g = open_gallery(get_settings())
    assert len(g) > 10
    ids = g.tile_ids()
    assert any(t.startswith("a_120m_") for t in ids) and any(t.startswith("b_120m_") for t in ids)
    meta = g.metadata(ids[0])
    assert meta["extent_m"] == pytest.approx(120.0, abs=2.0) and meta["lat"] == pytest.approx(
        47.8, abs=0.1)


def test_bad_maps_are_refused_clearly(tmp_path: Path) -> None:
    _write_map(tmp_path / "plain.tif", crs=None)
    with pytest.raises(MapTilingError, match="no coordinate reference system"):
        read_geotiff(tmp_path / "plain.tif")
    (tmp_path / "junk.tif").write_bytes(b"II*\x00 not really a tiff")
    with pytest.raises(MapTilingError, match="not a readable GeoTIFF"):
        read_geotiff(tmp_path / "junk.tif")
    get_settings.cache_clear()
    r = CliRunner().invoke(cli, ["index-gallery", str(tmp_path / "plain.tif")])
    assert r.exit_code != 0 and "no coordinate reference system" in (r.output + str(r.exception))
    (tmp_path / "folder").mkdir()
    r = CliRunner().invoke(cli, ["index-gallery", str(tmp_path / "folder"),
                                 str(tmp_path / "plain.tif")])
    assert r.exit_code == 2 and "not both" in r.output
