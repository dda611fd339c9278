from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from worker.synth import (
    SATELLITE_LIGHTING,
    Lighting,
    SynthConfig,
    TownConfig,
    generate,
    latlon_to_xy,
    make_dataset,
    make_town,
    render_topdown,
    xy_to_latlon,
)

SMALL_TOWN = TownConfig(size_m=512.0, urban_half_m=200.0)


def _cfg(**kw) -> SynthConfig:
    base = dict(scenes=1, seed=5, views=4, size=64, distractors=2, town=SMALL_TOWN)
    base.update(kw)
    return SynthConfig(**base)


def test_same_seed_same_data_other_seed_differs() -> None:
    a, b = generate(_cfg()), generate(_cfg())
    for sa, sb in zip(a.scenes, b.scenes, strict=True):
        assert sa.scene_id == sb.scene_id
        for ia, ib in zip(sa.images, sb.images, strict=True):
            np.testing.assert_array_equal(ia, ib)
    for ta, tb in zip(a.tiles, b.tiles, strict=True):
        assert ta.center_xy == tb.center_xy
        np.testing.assert_array_equal(ta.image, tb.image)
    c = generate(_cfg(seed=6))
    assert not np.array_equal(a.town.height, c.town.height)


def test_town_has_buildings_roads_and_trees() -> None:
    town = make_town(1, SMALL_TOWN)
    assert len(town.buildings) > 20
    assert town.hmax > 10
    roof = town.building_id >= 0
    assert 0.05 < roof.mean() < 0.6
    assert ((town.height > 3) & ~roof).any()  # tree canopies off the buildings
    for b in town.buildings:  # footprint boxes hold their height
        x0, x1, y0, y1 = b["box"]
        assert town.height_at(np.array([(x0 + x1) / 2]), np.array([(y0 + y1) / 2]))[0] >= 0


def test_layout_csv_and_ground_truth(tmp_path: Path) -> None:
    data = make_dataset(tmp_path, _cfg(scenes=2, distractors=3))
    root = tmp_path / "test"
    with open(root / "gallery_satellite.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["tile_id", "lat", "lon", "extent_m"]
    assert len(rows) == 5
    gt = json.loads((root / "ground_truth.json").read_text())
    for row in rows:
        tid = row["tile_id"]
        assert (root / "gallery_satellite" / tid / f"{tid}.jpg").is_file()
        x, y = latlon_to_xy(float(row["lat"]), float(row["lon"]))
        np.testing.assert_allclose([x, y], gt["tiles"][tid]["center_xy"], atol=0.01)
    assert len(gt["scenes"]) == 2
    for sid, sc in gt["scenes"].items():
        imgs = sorted((root / "query_drone" / sid).iterdir())
        assert [p.name for p in imgs] == [f"image-{k:02d}.jpeg" for k in range(1, 5)]
        assert sc["tile_id"] == sid
        tile = gt["tiles"][sid]
        # The target lies inside its true tile, and well inside.
        off = np.abs(np.subtract(sc["target_xy"], tile["center_xy"]))
        assert np.all(off < 0.1 * tile["extent_m"])
        # Every camera looks at the target: it projects to the image centre, in front.
        K = np.array(sc["camera"]["K"])
        p = np.array([*sc["target_xy"], 0.0, 1.0])
        for v in sc["views"]:
            xc = (np.array(v["viewmat"]) @ p)[:3]
            assert xc[2] > 100
            np.testing.assert_allclose((K @ xc / xc[2])[:2], [32, 32], atol=1e-6)
    assert {t.scene_id for t in data.tiles} == {None, *gt["scenes"]}


def test_latlon_roundtrip() -> None:
    lat, lon = xy_to_latlon(123.4, -567.8)
    np.testing.assert_allclose(latlon_to_xy(lat, lon), (123.4, -567.8), atol=1e-6)


def test_topdown_yaw_and_lighting() -> None:
    town = make_town(2, SMALL_TOWN)
    flat = Lighting(ambient=1.0)  # no shading: pure albedo, so rotations must agree exactly
    a = render_topdown(town, (10.0, 20.0), 64.0, 64, 0.0, flat).astype(int)
    b = render_topdown(town, (10.0, 20.0), 64.0, 64, 90.0, flat).astype(int)
    # yaw 90: view-up points west, so the north-up image rotated 90 deg clockwise.
    np.testing.assert_array_equal(np.rot90(a, k=-1), b)
    c = render_topdown(town, (10.0, 20.0), 64.0, 64, 0.0, SATELLITE_LIGHTING).astype(int)
    assert np.abs(a - c).mean() > 5


def test_cli_writes_layout(tmp_path: Path) -> None:
    from service.cli import cli

    res = CliRunner().invoke(
        cli, ["synth", str(tmp_path / "o"), "--views", "2", "--size", "48", "--distractors", "0"]
    )
    assert res.exit_code == 0, res.output
    assert len(list((tmp_path / "o/test/query_drone").glob("*/image-*.jpeg"))) == 2
    bad = CliRunner().invoke(cli, ["synth", str(tmp_path / "p"), "--views", "1"])
    assert bad.exit_code != 0 and "views" in bad.output


@pytest.mark.parametrize("n", [0, 1])
def test_bad_config_is_rejected(n: int) -> None:
    with pytest.raises(ValueError):
        SynthConfig(scenes=n, views=n)
