"""The demo's scene, localized with the default configuration, puts the true tile at rank 1.

`make demo` is the first thing a person sees: a wrong answer there is a bug. This runs the same
synthetic scene (service/commands/demo.py's ``demo_synth_config``) and the same options the demo
submits (the views, nothing else) through ``localize_scene``, without the API and the worker.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from service.commands.demo import DEMO_VIEWS, demo_synth_config
from service.config import get_settings
from service.db import upgrade_database
from service.jobs.gallery import index_gallery, open_gallery
from worker.datasets import open_dataset
from worker.evaluate import scene_record
from worker.pipeline import PipelineConfig, localize_scene
from worker.synth import make_dataset


@pytest.mark.slow
def test_demo_scene_with_the_defaults_is_rank_1(tmp_path: Path) -> None:
    make_dataset(tmp_path / "dataset", demo_synth_config())
    ds = open_dataset(tmp_path / "dataset", "university1652")
    settings = get_settings()
    upgrade_database(settings.resolved_database_url)
    index_gallery(ds.gallery_dir.parent, "university1652", settings=settings)
    gallery = open_gallery(settings)
    scene = ds.scenes[0]

    result = localize_scene(scene.images[0].parent, tmp_path / "job",
                            PipelineConfig.from_options({"views": DEMO_VIEWS}),
                            gallery=gallery, extractor=gallery.load_extractor())

    def tile_geo(tile_id: str) -> tuple[float, float] | None:
        m = gallery.metadata(tile_id)
        return None if m.get("lat") is None else (m["lat"], m["lon"])

    rec = scene_record(scene, result, tile_geo)
    assert result.mode == "full", result.notes
    assert rec["rank"] == 1, (rec["ranking"][:5], result.notes, rec["iteration_ranks"])
    assert rec["fix_error_m"] is not None
    print(f"demo scene: rank {rec['rank']}, fix error {rec['fix_error_m']:.1f} m, "
          f"iteration ranks {rec['iteration_ranks']}, timings {result.timings}")
