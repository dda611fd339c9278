"""Localize one scene end to end: the stage chain of paper §III, one plain function.

    ingest → SfM → ground plane → virtual camera T_0 (Eq. 7) → 3DGS training → render at T_0
    → e_0 (Eq. 8) → retrieval → iterative refinement (Eq. 9–11) → metric geo-fix

The same call serves the CLI (`geoloc localize`), the Celery job runner and the evaluation harness.
Modes reproduce the ablation of the paper's Table III: ``single`` (one drone image), ``mean`` (mean
of the drone images' features, the AnyLoc-style baseline), ``render`` (e_0 at T=0) and ``full``
(iterative). When SfM fails (too few images, nothing registers, degenerate geometry) the scene falls
back to the paper's single-image path and says so in ``notes``.

The stages live in ``worker.localize``: the run and its mode's plan (``run``, ``run_config``), the
adapters (``adapters``), reconstruction and splats (``reconstruction``), the retrieval steps
(``steps``) and the geo-fix (``scene_fix``); this module only chains them.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from worker.localize.adapters import GalleryTiles, SplatRenderer
from worker.localize.matching_verification import TileFeatureCache
from worker.localize.reconstruction import STAMP_NAME, reconstruct, stamp_of, train_splats
from worker.localize.refinement import Extractor
from worker.localize.run import MODE_PLANS, PipelineError, Progress, Run
from worker.localize.run_config import PipelineConfig
from worker.localize.scene_fix import fix_scene
from worker.localize.steps import (
    EarlyDroneFeatures,
    drone_features,
    final_ranking,
    initial_state,
    match_pictures,
    refine_scene,
    retrieve_from_drone_images,
)
from worker.options import MODES, PRESETS
from worker.result import LocalizationResult
from worker.sfm import SfMConfig

if TYPE_CHECKING:
    from worker.gallery.store import Gallery

log = logging.getLogger(__name__)

__all__ = [
    "MODES", "PRESETS", "STAMP_NAME", "GalleryTiles", "PipelineConfig", "PipelineError",
    "SplatRenderer", "localize_scene",
]


def localize_scene(
    images_dir: Path,
    work_dir: Path,
    cfg: PipelineConfig,
    progress: Progress | None = None,
    *,
    gallery: Gallery,
    extractor: Extractor | None = None,
    device: str = "cpu",
    threads: int | None = None,
) -> LocalizationResult:
    """Localize the drone images in ``images_dir`` (folder or zip) against ``gallery``.

    ``cfg``: the job's options (``PipelineConfig.from_options``). Artefacts go under
    ``work_dir``: ``recon/`` (working images, COLMAP model, scene record, splats) and
    ``renders/T<t>.png``; render paths in the result are relative to ``work_dir``.
    ``progress(stage, fraction, detail)`` reports "reconstructing", "training" and "retrieving".
    ``gallery``: the indexed tiles; ``extractor``: defaults to the one that built it.
    ``device``: where the splats train (``cpu``, ``cuda``; CUDA trains through gsplat).
    ``threads``: COLMAP's threads (default: SfMConfig's), e.g. the worker's share of the cores.
    """
    if not isinstance(cfg, PipelineConfig):  # job options: PipelineConfig.from_options(options)
        raise TypeError(f"localize_scene takes a PipelineConfig, not {type(cfg).__name__}")
    run = Run(cfg, MODE_PLANS[cfg.mode], Path(work_dir), progress or (lambda *_: None), device)
    log.info("localize %s with %s", images_dir, cfg)
    tiles, extractor = _open_gallery(gallery, extractor, cfg)
    # Choices the option table checked.
    sfm_cfg = SfMConfig(sift=cfg.sfm_sift, matcher=cfg.sfm_pairs)  # type: ignore[arg-type]
    if threads is not None:
        sfm_cfg = replace(sfm_cfg, num_threads=threads)
    stamp = stamp_of(images_dir, cfg, sfm_cfg, device)
    with EarlyDroneFeatures(run, extractor) as early:
        record, model, images = reconstruct(run, Path(images_dir), stamp, sfm_cfg,
                                            beside_mapping=early.start)
        query, drone_mean = drone_features(run, extractor, images, early)
    if record is None:  # no scene: the drone images are all the evidence (paper §III-A.1)
        return retrieve_from_drone_images(run, tiles, query, drone_mean)
    if model is None:
        model = train_splats(record, cfg, run.report, run.timings, device)
        (run.work_dir / "recon" / STAMP_NAME).write_text(json.dumps(stamp))
    renderer = SplatRenderer(model, cfg.render_size)
    run.report("retrieving", 0.0, {"iteration": 0})
    t0 = time.perf_counter()
    state0, drone_ranking, companions = initial_state(run, record, renderer, extractor, tiles,
                                                      query, drone_mean)
    cache = TileFeatureCache()
    states = refine_scene(run, state0, renderer, extractor, tiles, cache, companions)
    run.timings["retrieve_s"] = time.perf_counter() - t0
    final, checks = final_ranking(run, states[-1], tiles, cache, drone_ranking)
    match_pictures(run, [*states[:-1], final], tiles)
    location, final = fix_scene(record, final, tiles, cfg, checks)
    run.report("retrieving", 1.0, {"iteration": final.iteration})
    return run.result(run.plan.name, final.ranking, location)


def _open_gallery(gallery: Gallery, extractor: Extractor | None,
                  cfg: PipelineConfig) -> tuple[GalleryTiles, Extractor]:
    """The gallery as the refinement's tile interface, checked against the config, and the
    extractor that built it."""
    if not len(gallery):
        raise PipelineError("the satellite gallery is empty: index one with `geoloc index-gallery`")
    if cfg.extractor is not None and cfg.extractor != gallery.extractor_name:
        raise PipelineError(
            f"the gallery was indexed with extractor {gallery.extractor_name!r}, not "
            f"{cfg.extractor!r}: re-index it with that extractor or drop the option"
        )
    return GalleryTiles(gallery, cfg.prior), extractor or gallery.load_extractor()
