"""GeoJSON output validated against the RFC 7946 rules, and the one tile-rotation sign."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from rfc7946 import validate_rfc7946

from worker.geo import distance_m, latlon_to_offset, tile_pixel_to_latlon
from worker.geojson import feature_collection, ring_area, tile_footprint
from worker.result import GeoFix, IterationRecord, LocalizationResult, TileScore, with_tile_geo

ZURICH = (47.3769, 8.5417)  # lat, lon: far enough apart to catch a swapped order


def _result(rotations: list[float]) -> LocalizationResult:
    tiles = [
        TileScore(f"t{i}", 0.9 - 0.1 * i, ZURICH[0] + 0.003 * i, ZURICH[1] - 0.004 * i, 250.0, r)
        for i, r in enumerate(rotations)
    ]
    tiles.append(TileScore("nogeo", 0.1))
    last = IterationRecord(1, tiles, inliers={"t0": 57, "t1": 3}, accepted=["t0"])
    return LocalizationResult(
        "full", tiles, GeoFix(ZURICH[0] + 0.0001, ZURICH[1] + 0.0002, 4.5),
        [IterationRecord(0, list(reversed(tiles))), last],
    )


def test_feature_collection_follows_rfc7946() -> None:
    doc = feature_collection(_result([0.0, 30.0, -135.0, 90.0, 359.0]))
    validate_rfc7946(doc)
    # It survives a JSON round trip unchanged (plain types only).
    assert json.loads(json.dumps(doc)) == doc
    kinds = [f["properties"]["kind"] for f in doc["features"]]
    assert kinds == ["fix"] + ["tile"] * 5
    fix = doc["features"][0]
    assert fix["geometry"]["coordinates"] == pytest.approx([ZURICH[1] + 0.0002,
                                                            ZURICH[0] + 0.0001])  # lon first
    assert fix["properties"]["uncertainty_m"] == 4.5
    t0, t1 = doc["features"][1]["properties"], doc["features"][2]["properties"]
    assert (t0["rank"], t0["score"], t0["inliers"], t0["accepted"]) == (1, 0.9, 57, True)
    assert (t1["rank"], t1["inliers"], t1["accepted"]) == (2, 3, False)
    assert doc["features"][3]["properties"]["inliers"] is None
    assert doc["omitted_tiles"] == [{"tile_id": "nogeo", "reason": "no geo-reference"}]


@pytest.mark.parametrize("rotation", [0.0, 17.0, 90.0, -60.0, 180.0])
def test_tile_polygon_is_the_tile_footprint(rotation: float) -> None:
    tile = TileScore("t", 0.5, ZURICH[0], ZURICH[1], 300.0, rotation)
    ring = tile_footprint(tile)
    corners = ring[:-1]
    # Centre at the tile centre, sides of extent_m, diagonals of extent_m * sqrt(2).
    assert np.mean([p[1] for p in corners]) == pytest.approx(ZURICH[0], abs=1e-7)
    assert np.mean([p[0] for p in corners]) == pytest.approx(ZURICH[1], abs=1e-7)
    for a, b in zip(ring[:-1], ring[1:], strict=True):
        assert distance_m(a[1], a[0], b[1], b[0]) == pytest.approx(300.0, rel=1e-3)
    assert distance_m(ring[0][1], ring[0][0], ring[2][1], ring[2][0]) == pytest.approx(
        300.0 * math.sqrt(2), rel=1e-3)
    assert ring_area(ring) > 0


def test_north_up_tile_footprint_is_axis_aligned() -> None:
    ring = tile_footprint(TileScore("t", 0.5, ZURICH[0], ZURICH[1], 300.0, 0.0))
    east, north = latlon_to_offset(ZURICH[0], ZURICH[1], ring[0][1], ring[0][0])
    assert (east, north) == pytest.approx((-150.0, 150.0), abs=0.01)  # top-left is north-west


def test_antimeridian_tile_is_left_out_and_said_so() -> None:
    tiles = [TileScore("edge", 0.5, 10.0, 179.9999, 500.0, 0.0)]
    doc = feature_collection(LocalizationResult("full", tiles, GeoFix(10.0, 180.5, 3.0), []))
    validate_rfc7946(doc)
    assert doc["features"][0]["geometry"]["coordinates"][0] == pytest.approx(-179.5)
    assert doc["omitted_tiles"][0]["tile_id"] == "edge"
    assert "antimeridian" in doc["omitted_tiles"][0]["reason"]


def test_out_of_range_latitude_is_refused() -> None:
    with pytest.raises(ValueError, match="WGS84"):
        feature_collection(LocalizationResult("full", [], GeoFix(91.0, 0.0, 1.0), []))


def test_with_tile_geo_fills_every_ranking_and_round_trips() -> None:
    class Ref:
        def __init__(self, lat: float, lon: float) -> None:
            self.lat, self.lon, self.extent_m, self.rotation_deg = lat, lon, 200.0, 12.0

    calls: list[str] = []

    def georef(tile_id: str) -> Ref | None:
        calls.append(tile_id)
        return None if tile_id == "b" else Ref(1.0, 2.0)

    ranking = [TileScore("a", 0.9), TileScore("b", 0.8)]
    res = LocalizationResult("full", ranking, None, [IterationRecord(0, list(ranking))])
    out = with_tile_geo(res, georef)
    assert sorted(calls) == ["a", "b"]  # each tile looked up once
    assert out.ranking[0] == TileScore("a", 0.9, 1.0, 2.0, 200.0, 12.0)
    assert out.ranking[1] == TileScore("b", 0.8)
    assert out.iterations[0].ranking == out.ranking
    assert res.ranking[0].lat is None  # the input is left alone
    back = LocalizationResult.from_json(json.loads(json.dumps(out.to_json())))
    assert back.ranking == out.ranking
    # A result stored before tiles carried coordinates still loads.
    old = {"mode": "full", "ranking": [{"tile_id": "a", "score": 0.5}], "location": None,
           "iterations": [{"iteration": 0, "ranking": [], "inliers": {}}]}
    assert LocalizationResult.from_json(old).ranking == [TileScore("a", 0.5)]


# --- the tile rotation sign, pinned once ---------------------------------------------------


def test_rotation_is_counter_clockwise_from_north() -> None:
    lat0, lon0, size, extent = ZURICH[0], ZURICH[1], 100, 200.0
    # A pixel straight above the centre lies north at 0 deg, west at +90, east at -90.
    top = (size / 2, 0.0)
    for rot, (east, north) in {0.0: (0, 100), 90.0: (-100, 0), -90.0: (100, 0),
                               180.0: (0, -100)}.items():
        lat, lon = tile_pixel_to_latlon(*top, size, size, lat0, lon0, extent, rot)
        assert latlon_to_offset(lat0, lon0, lat, lon) == pytest.approx((east, north), abs=1e-6)
    # Image right points north at +90 deg: the image axes turned counter-clockwise.
    lat, lon = tile_pixel_to_latlon(size, size / 2, size, size, lat0, lon0, extent, 90.0)
    assert latlon_to_offset(lat0, lon0, lat, lon) == pytest.approx((0, 100), abs=1e-6)


@pytest.mark.parametrize("yaw", [0.0, 35.0, 90.0, -120.0])
def test_synthetic_tiles_share_the_rotation_sign(yaw: float) -> None:
    """The synthetic gallery's tiles (yaw_deg of topdown_grid, world x east / y north) map
    back through tile_pixel_to_latlon with rotation_deg = yaw onto the same ground points."""
    from worker.synth.render import topdown_grid

    size, extent, centre = 16, 240.0, (30.0, -50.0)
    x, y = topdown_grid(centre, extent, size, yaw)
    lat0, lon0 = ZURICH
    for row, col in [(0, 0), (0, size - 1), (size - 1, 3), (7, 11)]:
        lat, lon = tile_pixel_to_latlon(col + 0.5, row + 0.5, size, size, lat0, lon0, extent, yaw)
        east, north = latlon_to_offset(lat0, lon0, lat, lon)
        assert (east, north) == pytest.approx(
            (x[row, col] - centre[0], y[row, col] - centre[1]), abs=1e-6)
