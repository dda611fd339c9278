"""A scene flown over a GeoTIFF map is located through it end to end, wherever it sits in the
grid: the map is cut with one command, the scene straddles tile borders, and the defaults find
the tile that holds it and a metric fix."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from service.cli import cli
from service.config import get_settings
from service.jobs.gallery import open_gallery
from worker.pipeline import PipelineConfig, localize_scene
from worker.synth import SynthConfig, TownConfig, generate
from worker.synth.geometry import latlon_to_xy
from worker.synth.geotiff import write_town_geotiff

TILE_M = 200.0


@pytest.mark.slow
def test_a_scene_across_tile_borders_is_located_through_a_geotiff(tmp_path: Path) -> None:
    data = generate(SynthConfig(scenes=1, seed=12, views=24, size=256, distractors=0,
                                town=TownConfig(size_m=1400.0)))  # fmt: skip
    scene = data.scenes[0]
    scene_dir = tmp_path / "flight"
    scene_dir.mkdir()
    for k, img in enumerate(scene.images):
        cv2.imwrite(str(scene_dir / f"image-{k + 1:02d}.jpeg"), img[..., ::-1])
    # A 600 m map cut every 200 m from its corner puts the target 10 m from one tile border
    # and 20 m from another: the scene spans up to four tiles.
    target = scene.target_xyz[:2]
    centre = (float(target[0]) + 90.0, float(target[1]) - 80.0)
    write_town_geotiff(data.town, tmp_path / "map.tif", centre, 3 * TILE_M, 1200)

    get_settings.cache_clear()
    r = CliRunner().invoke(cli, ["index-gallery", str(tmp_path / "map.tif"), "--tile-extent-m",
                                 str(TILE_M), "--tile-stride-m", str(TILE_M), "--tile-px", "384"])
    assert r.exit_code == 0, r.output + str(r.exception)
    gallery = open_gallery(get_settings())

    def xy(tile_id: str) -> np.ndarray:
        m = gallery.metadata(tile_id)
        return np.array(latlon_to_xy(m["lat"], m["lon"]))

    ids = gallery.tile_ids()
    offsets = {t: float(np.max(np.abs(xy(t) - target))) for t in ids}
    true = min(offsets, key=offsets.__getitem__)
    assert len(ids) >= 9 and offsets[true] > 0.3 * TILE_M  # far from any tile's middle

    result = localize_scene(scene_dir, tmp_path / "job", PipelineConfig.from_options({"views": 24}),
                            gallery=gallery, extractor=gallery.load_extractor())
    assert result.mode == "full", result.notes
    assert result.location is not None
    fix = latlon_to_xy(result.location.lat, result.location.lon)
    err = math.dist(fix, target)
    print(f"top {result.ranking[0].tile_id} (true {true}), fix error {err:.1f} m, "
          f"inliers {result.iterations[-1].inliers}, timings {result.timings}")
    assert result.ranking[0].tile_id == true
    assert err < 10.0
