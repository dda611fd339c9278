from __future__ import annotations

import numpy as np
import pytest

from worker.geo import distance_m, latlon_to_offset, offset_to_latlon, tile_pixel_to_latlon
from worker.localize.geofix import TileGeoRef, convergence_point, locate


def test_offsets_round_trip() -> None:
    lat, lon = offset_to_latlon(30.0, 120.0, 150.0, -80.0)
    east, north = latlon_to_offset(30.0, 120.0, lat, lon)
    assert east == pytest.approx(150.0, abs=1e-6) and north == pytest.approx(-80.0, abs=1e-6)
    assert distance_m(30.0, 120.0, lat, lon) == pytest.approx(170.0, rel=1e-4)


def test_tile_pixel_geometry() -> None:
    # Right edge centre of a 200 m north-up tile is 100 m east; the top edge 100 m north.
    lat, lon = tile_pixel_to_latlon(384, 192, 384, 384, 10.0, 20.0, 200.0)
    assert latlon_to_offset(10.0, 20.0, lat, lon) == pytest.approx((100.0, 0.0), abs=1e-6)
    lat, lon = tile_pixel_to_latlon(192, 0, 384, 384, 10.0, 20.0, 200.0)
    assert latlon_to_offset(10.0, 20.0, lat, lon) == pytest.approx((0.0, 100.0), abs=1e-6)
    # A tile rotated 90° counter-clockwise has image right pointing north.
    lat, lon = tile_pixel_to_latlon(384, 192, 384, 384, 10.0, 20.0, 200.0, rotation_deg=90.0)
    assert latlon_to_offset(10.0, 20.0, lat, lon) == pytest.approx((0.0, 100.0), abs=1e-6)


def test_convergence_point_of_an_orbit() -> None:
    target = np.array([5.0, -3.0, 0.0])
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    centers = np.stack([40 * np.cos(ang), 40 * np.sin(ang), np.full_like(ang, 30.0)], 1) + target
    x, rms = convergence_point(centers, target - centers)
    np.testing.assert_allclose(x, target, atol=1e-9)
    assert rms < 1e-9
    with pytest.raises(ValueError, match="parallel"):
        convergence_point(centers, np.tile([0.0, 0.0, -1.0], (12, 1)))


def test_locate_through_similarity() -> None:
    tile = TileGeoRef(lat=10.0, lon=20.0, extent_m=200.0)
    # Render pixel (100, 100) maps to tile pixel (2*100 - 8, 2*100 + 0) = (192, 200):
    # 0 m east, 192 px tile -> (200 - 192) * 200/384 m south.
    S = np.array([[2.0, 0.0, -8.0], [0.0, 2.0, 0.0]])
    fix = locate((100.0, 100.0), S, tile, (384, 384), alignment_rms_px=3.0)
    east, north = latlon_to_offset(10.0, 20.0, fix.lat, fix.lon)
    assert east == pytest.approx(0.0, abs=1e-6)
    assert north == pytest.approx(-8 * 200 / 384, abs=1e-6)
    assert fix.uncertainty_m == pytest.approx(3.0 * 200 / 384)


def test_unverified_fix_falls_back_to_tile_centre() -> None:
    fix = locate((0.0, 0.0), None, TileGeoRef(1.0, 2.0, 100.0), (384, 384))
    assert (fix.lat, fix.lon) == pytest.approx((1.0, 2.0))
    assert fix.uncertainty_m == pytest.approx(70.71, abs=0.01)


def test_a_gallery_row_without_lat_lon_or_extent_has_no_georef() -> None:
    assert TileGeoRef.from_row(1.0, 2.0, 100.0, None) == TileGeoRef(1.0, 2.0, 100.0, 0.0)
    assert TileGeoRef.from_row(1.0, 2.0, 100.0, 7.5) == TileGeoRef(1.0, 2.0, 100.0, 7.5)
    for row in [(None, 2.0, 100.0, 0.0), (1.0, None, 100.0, 0.0), (1.0, 2.0, None, 0.0),
                (1.0, 2.0, 0.0, 0.0)]:
        assert TileGeoRef.from_row(*row) is None
