"""Tile local features made at index time: the same features a query would extract, kept per
recipe, dropped with their tile, backfilled for tiles indexed before, ignored when damaged."""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.config import Settings
from service.db import upgrade_database
from service.jobs.gallery import index_gallery, open_gallery
from tests.gallery.conftest import make_university, textured_tile, write_rgb
from worker.gallery.local_features import LOCAL_FEATURES_DIR, TileRecipe, default_recipe
from worker.localize.matching_verification import (
    MatchingConfig,
    extract_local_features,
    tile_view,
)


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    cfg = Settings(data_dir=tmp_path / "data")
    cfg.data_dir.mkdir()
    upgrade_database(cfg.resolved_database_url)
    return cfg


def _big_tiles(root: Path, n: int) -> Path:
    """Tiles larger than the working size, so the index's resize is exercised."""
    test = root / "test"
    for i in range(n):
        tid = f"{i + 1:04d}"
        im = cv2.resize(textured_tile(i, 160), (512, 512), interpolation=cv2.INTER_CUBIC)
        write_rgb(test / "gallery_satellite" / tid / f"{tid}.jpg", im)
    return test


def _query_side(path: Path, recipe: TileRecipe):  # type: ignore[no-untyped-def]
    """What verification extracted per query before features were stored."""
    rgb = cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1]
    cfg = MatchingConfig(max_features=recipe.max_features, tile_blur=recipe.tile_blur,
                         clahe=recipe.clahe)
    return extract_local_features(tile_view(rgb, recipe.size), None, cfg, tile=True)


def test_index_stores_what_the_query_would_extract(tmp_path: Path, settings: Settings) -> None:
    root = _big_tiles(tmp_path / "ds", 3)
    summary = index_gallery(root, "university1652", settings=settings)
    assert summary.added == 3
    gallery = open_gallery(settings)
    recipe = default_recipe()
    for tid in gallery.tile_ids():
        stored = gallery.tile_features(tid, recipe)
        assert stored is not None
        fresh = _query_side(gallery.image_path(tid), recipe)
        assert len(fresh.keypoints) > 50
        # Bit-exact: the descriptors travel as OpenCV's whole-number SIFT values.
        for a, b in [(stored.keypoints, fresh.keypoints), (stored.descriptors, fresh.descriptors),
                     (stored.angles, fresh.angles), (stored.sizes, fresh.sizes)]:
            assert a.dtype == b.dtype and np.array_equal(a, b)
    # Features made by another recipe are never read for this one.
    other = replace(recipe, tile_blur=recipe.tile_blur + 0.5)
    assert gallery.tile_features(gallery.tile_ids()[0], other) is None
    [entry] = gallery.feature_recipes()
    assert entry["key"] == recipe.key and entry["tiles"] == 3


def test_removed_tiles_lose_their_features(tmp_path: Path, settings: Settings) -> None:
    root = make_university(tmp_path / "ds", 3)
    index_gallery(root, "university1652", settings=settings)
    gallery = open_gallery(settings)
    recipe = default_recipe()
    gone = gallery.tile_ids()[0]
    row = gallery._row_of[gone]
    path = settings.gallery_dir / LOCAL_FEATURES_DIR / recipe.key / f"{row}.npz"
    assert path.is_file()
    gallery.remove([gone])
    assert not path.is_file()
    assert all(gallery.tile_features(t, recipe) is not None for t in gallery.tile_ids())


def test_a_gallery_indexed_without_features_gets_them_on_the_next_run(
    tmp_path: Path, settings: Settings
) -> None:
    root = make_university(tmp_path / "ds", 4)
    off = settings.model_copy(update={"tile_features": False})
    assert index_gallery(root, "university1652", settings=off).added == 4
    gallery = open_gallery(settings)
    assert all(gallery.tile_features(t, default_recipe()) is None for t in gallery.tile_ids())
    again = index_gallery(root, "university1652", settings=settings)
    assert (again.added, again.skipped, again.features_added) == (0, 4, 4)
    assert any("local features added to 4 tiles" in line for line in again.lines())
    gallery = open_gallery(settings)
    assert all(gallery.tile_features(t, default_recipe()) is not None for t in gallery.tile_ids())
    # A third run has nothing left to do.
    assert index_gallery(root, "university1652", settings=settings).features_added == 0


def test_a_damaged_feature_file_is_ignored_not_trusted(
    tmp_path: Path, settings: Settings, caplog: pytest.LogCaptureFixture
) -> None:
    root = make_university(tmp_path / "ds", 2)
    index_gallery(root, "university1652", settings=settings)
    gallery = open_gallery(settings)
    recipe = default_recipe()
    tid = gallery.tile_ids()[0]
    path = settings.gallery_dir / LOCAL_FEATURES_DIR / recipe.key / f"{gallery._row_of[tid]}.npz"
    path.write_bytes(path.read_bytes()[:40])  # a torn copy
    with caplog.at_level(logging.WARNING):
        assert gallery.tile_features(tid, recipe) is None
    assert "unreadable tile features" in caplog.text
    assert gallery.tile_features(gallery.tile_ids()[1], recipe) is not None


def test_verification_reads_the_stored_features_and_extracts_the_rest(
    tmp_path: Path, settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    from worker.localize import adapters

    root = _big_tiles(tmp_path / "ds", 2)
    index_gallery(root, "university1652", settings=settings)
    tiles = adapters.GalleryTiles(open_gallery(settings))
    recipe = default_recipe()
    tid = tiles.gallery.tile_ids()[0]
    calls: list[int] = []
    real = adapters.extract_local_features
    monkeypatch.setattr(adapters, "extract_local_features",
                        lambda *a, **k: calls.append(1) or real(*a, **k))
    stored = tiles.tile_features(tid, recipe.size, recipe.matching())
    assert calls == []  # no SIFT pass for a tile the index described
    fresh = _query_side(tiles.gallery.image_path(tid), recipe)
    assert np.array_equal(stored.descriptors, fresh.descriptors)
    # Another working size has no stored features: extracted, and equal to the query path.
    other = replace(recipe, size=recipe.size // 2)
    made = tiles.tile_features(tid, other.size, other.matching())
    assert calls == [1]
    assert np.array_equal(made.keypoints, _query_side(tiles.gallery.image_path(tid),
                                                      other).keypoints)
