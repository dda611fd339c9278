"""End to end on a tiny synthetic town: SfM → splats → T=0 render → retrieval → refinement."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from service.config import get_settings
from service.db import upgrade_database
from worker.pipeline import PipelineConfig, PipelineError, localize_scene


@pytest.fixture(scope="module")
def town(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from worker.synth import SynthConfig, make_dataset

    root = tmp_path_factory.mktemp("town")
    make_dataset(root, SynthConfig(scenes=1, views=20, size=256, distractors=5, seed=11))
    return root / "test"


@pytest.fixture(scope="module")
def fitted(town: Path):  # type: ignore[no-untyped-def]
    """The offline extractor fitted on the gallery, and the tiles' vectors (fit once per module)."""
    from worker.features import get_extractor
    from worker.gallery.ingest import scan_gallery

    scan = scan_gallery(town, "university1652")
    images = [cv2.imread(str(t.path))[..., ::-1].copy() for t in scan.tiles]
    extractor = get_extractor("offline")
    extractor.fit(images)
    return scan.tiles, extractor.extract(images), extractor


@pytest.fixture()
def gallery(fitted):  # type: ignore[no-untyped-def]
    from service.jobs.gallery import open_gallery

    tiles, vectors, extractor = fitted
    settings = get_settings()
    upgrade_database(settings.resolved_database_url)
    g = open_gallery(settings)
    g.add(tiles, vectors, extractor)
    return g, extractor


def _scene_dir(town: Path) -> Path:
    return next((town / "query_drone").iterdir())


@pytest.mark.slow
def test_full_mode_end_to_end(town: Path, gallery, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    g, extractor = gallery
    stages: list[str] = []
    result = localize_scene(
        _scene_dir(town),
        tmp_path / "job",
        # The paper's setting (K = 10, fused-cosine order): the default re-ranks by inliers.
        PipelineConfig.from_options({"preset": "paper", "mode": "full", "views": 20,
                                     "iterations": 1, "splat_iterations": 150}),
        lambda stage, fraction, detail: stages.append(stage),
        gallery=g,
        extractor=extractor,
    )
    assert result.mode == "full" and not result.notes
    assert [it.iteration for it in result.iterations] == [0, 1]
    assert {t.tile_id for t in result.ranking} == set(g.tile_ids())
    scores = [t.score for t in result.ranking]
    assert scores == sorted(scores, reverse=True)
    for it in result.iterations:
        png = cv2.imread(str(tmp_path / "job" / it.render_path))
        assert png.shape == (384, 384, 3) and png.std() > 5  # a real render, not a blank
        assert it.camera["extent_w"] > 0
    assert len(result.iterations[1].inliers) == 6  # all K=10 capped at the 6 tiles
    assert (tmp_path / "job" / "recon" / "splats" / "point_cloud.ply").is_file()
    assert result.location is not None and result.location.uncertainty_m > 0
    assert {"reconstructing", "training", "retrieving"} <= set(stages)
    assert set(result.timings) >= {"reconstruct_s", "train_s", "retrieve_s"}

    # Same input and reconstruction settings: the second run (another mode) reuses the splats.
    again = localize_scene(
        _scene_dir(town),
        tmp_path / "job",
        PipelineConfig.from_options({"preset": "paper", "mode": "render", "views": 20,
                                     "splat_iterations": 150}),
        gallery=g,
        extractor=extractor,
    )
    assert any("reused" in n for n in again.notes) and "train_s" not in again.timings
    assert [t.tile_id for t in again.ranking] == [t.tile_id for t in result.iterations[0].ranking]

    # The orthophoto and pooled verification on the same splats: they run and verify.
    ortho = localize_scene(
        _scene_dir(town), tmp_path / "job",
        PipelineConfig.from_options({
            "mode": "full", "views": 20, "splat_iterations": 150, "iterations": 1,
            "extent_factors": [1.0, 2.0], "orthophoto": True, "match_pool_views": True}),
        gallery=g, extractor=extractor,
    )
    mosaic = cv2.imread(str(tmp_path / "job" / "renders" / "T0_mosaic.png"))
    assert mosaic is not None and mosaic.std() > 5
    assert ortho.iterations[1].inliers and max(ortho.iterations[1].inliers.values()) > 0
    assert ortho.location is not None

    # Other splat settings, same reconstruction: SfM is reused, the splats are trained again
    # (and the next run with these settings reuses both).
    steps = PipelineConfig.from_options({"mode": "render", "views": 20, "splat_iterations": 30})
    fewer = localize_scene(_scene_dir(town), tmp_path / "job", steps, gallery=g,
                           extractor=extractor)
    assert any("splats are trained again" in n for n in fewer.notes), fewer.notes
    assert "train_s" in fewer.timings and fewer.timings["reconstruct_s"] < 5
    again = localize_scene(_scene_dir(town), tmp_path / "job", steps, gallery=g,
                           extractor=extractor)
    assert any("reconstruction and splats" in n for n in again.notes)
    assert "train_s" not in again.timings


def test_two_images_fall_back_to_the_drone_images(town: Path, gallery, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    g, extractor = gallery
    src = tmp_path / "two"
    src.mkdir()
    for p in sorted(_scene_dir(town).iterdir())[:2]:
        (src / p.name).write_bytes(p.read_bytes())
    # Defaults: f0 is the drone images' mean, and so is the fallback without a reconstruction.
    result = localize_scene(src, tmp_path / "job", PipelineConfig.from_options({"mode": "full"}),
                            gallery=g, extractor=extractor)
    assert result.mode == "mean"
    assert any("drone images alone" in n for n in result.notes)
    assert len(result.ranking) == 6 and len(result.iterations) == 1
    # The paper's f0 is one drone image: its fallback is the single-image path.
    paper = localize_scene(src, tmp_path / "job2",
                           PipelineConfig.from_options({"mode": "full", "preset": "paper"}),
                           gallery=g, extractor=extractor)  # fmt: skip
    assert paper.mode == "single"


def test_mean_baseline_needs_no_reconstruction(town: Path, gallery, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    g, extractor = gallery
    result = localize_scene(
        _scene_dir(town),
        tmp_path / "job",
        PipelineConfig.from_options({"mode": "mean", "views": 8}),
        gallery=g,
        extractor=extractor,
    )
    assert result.mode == "mean" and len(result.ranking) == 6
    assert not (tmp_path / "job" / "recon" / "sfm").exists()


def test_bad_options_and_inputs_are_explained(town: Path, gallery, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    g, extractor = gallery
    with pytest.raises(ValueError, match="unknown option"):
        PipelineConfig.from_options({"iterashuns": 2})
    with pytest.raises(ValueError, match="mode"):
        PipelineConfig.from_options({"mode": "magic"})
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "a.jpg").write_bytes(b"not an image")
    with pytest.raises(PipelineError):
        localize_scene(junk, tmp_path / "job", PipelineConfig(), gallery=g, extractor=extractor)


def test_empty_gallery_is_refused(tmp_path: Path) -> None:
    from service.jobs.gallery import open_gallery

    settings = get_settings()
    upgrade_database(settings.resolved_database_url)
    with pytest.raises(PipelineError, match="gallery is empty"):
        localize_scene(tmp_path, tmp_path / "job", PipelineConfig(),
                       gallery=open_gallery(settings))


def test_options_round_trip_paper_preset_matches_paper() -> None:
    cfg = PipelineConfig.from_options({"preset": "paper"})
    assert (cfg.iterations, cfg.top_k, cfg.interpolation, cfg.lambda_s, cfg.min_inliers) == (
        2,
        10,
        0.8,
        0.5,
        50,
    )
    assert cfg.render_size == 384 and cfg.preset == "paper"
    assert PipelineConfig.from_options({}).preset == "cpu"  # the measured values are the default
    cpu = PipelineConfig.from_options({"preset": "cpu", "top_k": 30})
    assert (cpu.top_k, cpu.min_inliers) == (30, 8)  # explicit options win over the preset
    with pytest.raises(ValueError, match="preset"):
        PipelineConfig.from_options({"preset": "fast"})
    assert np.isclose(cfg.refinement().interpolation, 0.8)


def test_unset_options_keep_the_preset_and_budget_is_validated() -> None:
    # CLI flags and API fields left out arrive as None: they must not erase a preset's value.
    cpu = PipelineConfig.from_options({"preset": "cpu", "splat_iterations": None, "top_k": None})
    assert (cpu.splat_iterations, cpu.top_k) == (400, 100)
    assert PipelineConfig.from_options({"splat_max_gaussians": 20000}).splat_max_gaussians == 20000
    with pytest.raises(ValueError, match="splat_max_gaussians"):
        PipelineConfig.from_options({"splat_max_gaussians": 10})


def test_localize_scene_takes_a_config_and_each_mode_has_a_plan(tmp_path: Path) -> None:
    from worker.localize.run import MODE_PLANS
    from worker.options import MODES

    with pytest.raises(TypeError, match="PipelineConfig"):
        localize_scene(tmp_path, tmp_path / "job", {}, gallery=None)  # type: ignore[arg-type]
    assert list(MODE_PLANS) == list(MODES)
    assert all(plan.name == mode for mode, plan in MODE_PLANS.items())
