"""The harder benchmark family: each knob changes what it says and nothing else."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from worker.synth import SynthConfig, TownConfig, generate, make_town
from worker.synth.dataset import extra_distractors
from worker.synth.suite import SEED_SETS, SETTINGS, setting
from worker.synth.town import season_shift

SMALL = TownConfig(size_m=512.0, urban_half_m=200.0)


def test_defaults_keep_the_original_towns() -> None:
    # The new knobs at their defaults draw nothing new: a town is still f(seed, old config).
    a = make_town(3, SMALL)
    b = make_town(3, replace(SMALL, ground_noise=0.22, grain=0.0, roof_colors=7, landmarks=True))
    np.testing.assert_array_equal(a.albedo, b.albedo)
    np.testing.assert_array_equal(a.height, b.height)


def test_texture_knobs_change_the_albedo_not_the_geometry_of_roads() -> None:
    plain = make_town(3, SMALL)
    hard = make_town(3, replace(SMALL, grain=0.3, roof_colors=1, landmarks=False))
    assert not np.array_equal(plain.albedo, hard.albedo)
    # One roof colour: roof hues spread far less than with the full palette.
    def hue_spread(town) -> float:  # type: ignore[no-untyped-def]
        roofs = town.albedo[town.building_id >= 0]
        return float((roofs / roofs.sum(axis=1, keepdims=True)).std(axis=0).max())

    one_roof = make_town(3, replace(SMALL, roof_colors=1))
    assert hue_spread(one_roof) < 0.6 * hue_spread(plain)


def test_season_shift_moves_vegetation_only() -> None:
    town = make_town(4, SMALL)
    autumn = season_shift(town, 0.8)
    changed = np.any(np.abs(autumn.albedo - town.albedo) > 1e-6, axis=-1)
    assert changed.mean() > 0.2
    assert not changed[town.building_id >= 0].any()
    assert season_shift(town, 0.0) is town


def test_extra_distractors_leave_the_scenes_alone_and_keep_clear_of_targets() -> None:
    cfg = SynthConfig(scenes=1, seed=5, views=3, size=64, distractors=2, town=SMALL,
                      tile_extent_m=120.0)  # fmt: skip
    data = generate(cfg)
    target = data.scenes[0].target_xyz[:2]
    extra = extra_distractors(cfg, 5)
    assert [t.tile_id for t in extra] == [f"x{i:04d}" for i in range(1, 6)]
    for t in extra:
        assert np.max(np.abs(np.asarray(t.center_xy) - target)) >= 0.5 * cfg.tile_extent_m
    again = generate(cfg)  # generating extras did not change what generate() makes
    np.testing.assert_array_equal(again.scenes[0].images[0], data.scenes[0].images[0])


def test_an_impossible_gallery_is_refused_not_looped_on() -> None:
    cfg = SynthConfig(scenes=1, seed=5, views=3, size=64, distractors=3, town=SMALL,
                      tile_extent_m=500.0)  # fmt: skip
    with pytest.raises(ValueError, match="cannot place"):
        generate(cfg)


def test_suite_has_at_least_six_settings_and_disjoint_seed_sets() -> None:
    assert len(SETTINGS) >= 6
    assert not set(SEED_SETS["dev"]) & set(SEED_SETS["report"])
    assert all(s.tile_jitter >= 0.2 for s in SETTINGS.values())  # centre snapping cannot score
    assert setting("low-orbit", 9).seed == 9
    with pytest.raises(ValueError, match="unknown suite setting"):
        setting("nope", 1)


def test_grid_layout_cuts_the_whole_town_and_the_target_may_sit_anywhere() -> None:
    cfg = SynthConfig(scenes=2, seed=5, views=3, size=64, layout="grid", grid_stride=0.5,
                      town=SMALL, tile_extent_m=120.0, target_region=0.9)  # fmt: skip
    data = generate(cfg)
    centres = np.array([t.center_xy for t in data.tiles])
    steps = np.unique(np.round(np.diff(np.unique(centres[:, 0])), 6))
    assert steps.tolist() == [60.0]  # a regular grid at the stride
    assert len(data.tiles) >= 36 and len({t.tile_id for t in data.tiles}) == len(data.tiles)
    for sc in data.scenes:
        true = next(t for t in data.tiles if t.scene_id == sc.scene_id)
        assert true.tile_id == sc.scene_id
        off = np.max(np.abs(sc.target_xyz[:2] - np.asarray(true.center_xy)))
        # its tile is the one whose middle is nearest, wherever in the tile the target sits
        assert off <= 0.5 * 60.0 + 1e-6
        others = [np.max(np.abs(sc.target_xyz[:2] - np.asarray(t.center_xy)))
                  for t in data.tiles if t is not true]
        assert min(others) >= off
    assert extra_distractors(cfg, 5) == []  # a grid already covers its town
    with pytest.raises(ValueError, match="layout"):
        SynthConfig(layout="spiral")


def test_relief_raises_the_ground_and_buildings_stay_level() -> None:
    flat = make_town(3, SMALL)
    hilly = make_town(3, replace(SMALL, relief_m=20.0, relief_scale_m=150.0))
    assert flat.terrain is None and hilly.terrain is not None
    assert 39.0 < float(np.ptp(hilly.terrain)) <= 40.0 + 1e-3  # ± 20 m
    ground = hilly.building_id < 0
    np.testing.assert_allclose(hilly.height[ground] - hilly.terrain[ground], flat.height[ground],
                               atol=1e-4)  # fmt: skip
    b = hilly.buildings[0]
    roof = hilly.building_id == b["id"]
    assert float(np.ptp(hilly.height[roof])) < float(np.ptp(flat.height[roof])) + 1e-4
    # The drone orbits the target on the ground, not at z = 0.
    cfg = SynthConfig(scenes=1, seed=3, views=3, size=64, distractors=1, town=hilly.config,
                      tile_extent_m=120.0)  # fmt: skip
    target = generate(cfg).scenes[0].target_xyz
    assert target[2] == pytest.approx(hilly.ground_at(target[0], target[1]))


def test_years_apart_changes_buildings_and_trees_not_roads() -> None:
    from worker.synth.town import years_apart

    town = make_town(4, SMALL)
    later = years_apart(town, 0.4)
    assert years_apart(town, 0.0) is town
    ids = {b["id"] for b in town.buildings}
    kept = set(np.unique(later.building_id[later.building_id >= 0]).tolist())
    gone = ids - kept
    assert 0.1 * len(ids) < len(gone) < 0.35 * len(ids)  # ~ a fifth are construction sites
    site = np.isin(town.building_id, list(gone))
    assert np.all(later.height[site] == 0.0)  # flat ground where they stood
    roofs = (later.building_id >= 0)
    recoloured = np.any(np.abs(later.albedo[roofs] - town.albedo[roofs]) > 1e-6, axis=-1)
    assert 0.05 < recoloured.mean() < 0.5
    # Roads and bare ground (nothing standing, no building) keep their albedo.
    bare = (town.building_id < 0) & (town.height < 0.01)
    assert np.array_equal(later.albedo[bare], town.albedo[bare])
