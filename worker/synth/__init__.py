"""Synthetic drone/satellite data we own: a procedural 2.5-D town and its renders.

See :mod:`worker.synth.town` for the world frame, :mod:`worker.synth.geometry` for the lat/lon
mapping and :mod:`worker.synth.dataset` for the University-1652 layout.
"""

from worker.synth.dataset import (
    SynthConfig,
    SynthData,
    SynthScene,
    SynthTile,
    generate,
    ground_truth,
    make_dataset,
    write_university1652,
)
from worker.synth.geometry import OrbitConfig, latlon_to_xy, look_at, pinhole_K, xy_to_latlon
from worker.synth.render import (
    DRONE_LIGHTING,
    SATELLITE_LIGHTING,
    Lighting,
    render_perspective,
    render_topdown,
    topdown_grid,
)
from worker.synth.town import Town, TownConfig, make_town

__all__ = [
    "DRONE_LIGHTING",
    "SATELLITE_LIGHTING",
    "Lighting",
    "OrbitConfig",
    "SynthConfig",
    "SynthData",
    "SynthScene",
    "SynthTile",
    "Town",
    "TownConfig",
    "generate",
    "ground_truth",
    "latlon_to_xy",
    "look_at",
    "make_dataset",
    "make_town",
    "pinhole_K",
    "render_perspective",
    "render_topdown",
    "topdown_grid",
    "write_university1652",
    "xy_to_latlon",
]
