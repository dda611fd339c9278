"""The method's claim on a generated benchmark where the baseline is weak: iterative rendering
(full mode) ranks the true tiles far better than the mean of the drone images' features."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.config import get_settings
from service.db import upgrade_database
from worker.metrics import rank_of, summarize
from worker.pipeline import PipelineConfig, localize_scene


@pytest.mark.slow
def test_full_mode_beats_the_mean_baseline(tmp_path: Path) -> None:
    from service.jobs.gallery import index_gallery, open_gallery
    from worker.datasets import open_dataset
    from worker.synth import SynthConfig, make_dataset

    make_dataset(
        tmp_path / "ds", SynthConfig(scenes=3, views=30, size=256, distractors=9, seed=202)
    )
    settings = get_settings()
    upgrade_database(settings.resolved_database_url)
    index_gallery(tmp_path / "ds" / "test", "university1652", settings=settings)
    gallery = open_gallery(settings)
    extractor = gallery.load_extractor()
    ds = open_dataset(tmp_path / "ds", "university1652")
    ranks: dict[str, list[int | None]] = {"mean": [], "full": []}
    for scene in ds.scenes:
        for mode in ranks:
            opts = {"mode": mode, "preset": "cpu", "views": 30, "splat_iterations": 400}
            res = localize_scene(
                scene.images[0].parent,
                tmp_path / "work" / scene.scene_id,
                PipelineConfig.from_options(opts),
                gallery=gallery,
                extractor=extractor,
            )
            ranks[mode].append(rank_of(scene.true_tile, [t.tile_id for t in res.ranking]))
    mean, full = summarize(ranks["mean"]), summarize(ranks["full"])
    print("ranks:", ranks)
    assert full["AP"] > mean["AP"] + 20.0, (mean, full)
    assert full["R@1"] > mean["R@1"], ranks
