"""The harder benchmark family (issue: refinement that holds beyond our own towns).

Each setting turns one knob that broke us on imagery we did not make: tile extent against the
orbited area, sun and season between drone and satellite, texture statistics, building heights,
flight altitude and tilt, view count and image size, terrain relief, and maps cut on a regular
grid. Every centred setting offsets the true tile's centre from the target by up to a quarter of
its extent, and the grid settings put the target anywhere in its tile, so a fix snapped to a
tile centre cannot score. Methods are chosen on the ``dev`` seeds and reported on the
``report`` seeds; no setting's numbers were looked at before the knobs were fixed here.
"""

from __future__ import annotations

from dataclasses import replace

from worker.synth.dataset import SynthConfig
from worker.synth.geometry import OrbitConfig
from worker.synth.render import SATELLITE_LIGHTING, Lighting
from worker.synth.town import TownConfig

SEED_SETS: dict[str, tuple[int, ...]] = {"dev": (201, 202), "report": (301, 302)}

_BASE = SynthConfig(
    scenes=2,
    views=30,
    size=256,
    sat_size=256,
    distractors=10,
    tile_extent_m=240.0,
    tile_jitter=0.25,
)

SETTINGS: dict[str, SynthConfig] = {
    # Today's generator, true tiles off-centre.
    "base": _BASE,
    # Tiles that cover 2x the default ground: the render sees a small part of the tile.
    "wide-tile": replace(
        _BASE,
        tile_extent_m=480.0,
        target_region=0.5,
        town=TownConfig(size_m=1600.0, urban_half_m=560.0),
    ),
    # A low orbit over a normal tile: the orbited area is a quarter of the tile's width.
    "low-orbit": replace(
        _BASE, orbit=OrbitConfig(alt_start_m=90.0, alt_end_m=55.0, pitch_deg=50.0)
    ),
    # Satellite from another season under an evening sun from the north-west.
    "season-sun": replace(
        _BASE,
        satellite_season=0.8,
        satellite_lighting=replace(
            SATELLITE_LIGHTING, sun_azimuth_deg=300.0, sun_elevation_deg=32.0, gamma=1.2
        ),
    ),
    # Fine noisy grass, two roof colours, no rooftop units, rims or markings.
    "low-texture": replace(
        _BASE,
        town=TownConfig(ground_noise=0.08, grain=0.3, roof_colors=2, landmarks=False),
    ),
    # Tall buildings seen from high up at a shallow angle.
    "tall-oblique": replace(
        _BASE,
        town=TownConfig(building_height_m=(12.0, 80.0)),
        orbit=OrbitConfig(alt_start_m=320.0, alt_end_m=200.0, pitch_deg=34.0),
    ),
    # Few, small images: 16 views at 192 px.
    "sparse-small": replace(_BASE, views=16, size=192),
    # 40-120 m buildings seen from 150-300 m (a real SUES-200 scene): a plane mosaic smears
    # them across the view. Appended last: the settings above keep their town slots.
    "tall": replace(
        _BASE,
        town=TownConfig(building_height_m=(40.0, 120.0)),
        orbit=OrbitConfig(alt_start_m=300.0, alt_end_m=150.0, pitch_deg=45.0),
    ),
    # A map cut on a regular grid, as a user's is: the target lies anywhere in its tile, often
    # near a border, and neighbouring tiles show the rest of the scene.
    "grid": replace(
        _BASE, layout="grid", grid_stride=1.0, target_region=0.5,
        town=TownConfig(size_m=1600.0, urban_half_m=560.0),
    ),
    # The same with tiles every half side: each point lies in four tiles.
    "grid-overlap": replace(
        _BASE, layout="grid", grid_stride=0.5, target_region=0.5,
        town=TownConfig(size_m=1600.0, urban_half_m=560.0),
    ),
    # Hills of ±30 m under the town (real towns are not flat): no single ground plane.
    "hills": replace(_BASE, town=TownConfig(relief_m=30.0, relief_scale_m=250.0)),
    # Satellite imagery from another year (the real 1518 case): 40 % of buildings a
    # construction site or re-roofed, trees gone over 40 % of the area, in a drier season.
    "other-year": replace(_BASE, satellite_changes=0.4, satellite_season=0.3),
    # A 3 km town cut every half tile (~550 tiles a town, over 1000 a seed set, as
    # University-1652's gallery): the K verified candidates are 1 % of the map, and retrieval
    # meets a neighbourhood of near-duplicate overlapping tiles.
    "grid-large": replace(
        _BASE, layout="grid", grid_stride=0.5, target_region=0.5,
        town=TownConfig(size_m=3000.0, urban_half_m=1100.0),
    ),
}


def setting(name: str, seed: int) -> SynthConfig:
    """The config of one setting for one town seed."""
    if name not in SETTINGS:
        raise ValueError(f"unknown suite setting {name!r}; known: {sorted(SETTINGS)}")
    return replace(SETTINGS[name], seed=seed)


__all__ = ["SEED_SETS", "SETTINGS", "Lighting", "setting"]
