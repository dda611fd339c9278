"""The retrieval steps of ``localize_scene``: the drone images' features, the T=0 state (Eq. 8),
iterative refinement (Eq. 9–11) and the final ranking; or, without a scene, retrieval from the
drone images alone. What each does for the run's mode is its ``ModePlan``'s."""

from __future__ import annotations

import time
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from worker.ground_mosaic import GroundMosaic, MosaicView
from worker.localize.adapters import GalleryTiles, SplatRenderer
from worker.localize.final_ranking import fuse_rankings, rerank_by_inliers
from worker.localize.geofix import locate
from worker.localize.initial_feature import initial_scene_feature
from worker.localize.match_picture import verification_pictures
from worker.localize.matching_verification import TileFeatureCache
from worker.localize.refinement import (
    Extractor,
    Hit,
    IterationState,
    Verification,
    refine,
    wider_views,
)
from worker.localize.run import Run, read_rgb, save_png, scores
from worker.localize.scene_fix import scene_centre
from worker.render_types import SceneRenderer
from worker.result import IterationRecord, LocalizationResult
from worker.scene import SceneRecord
from worker.surface import SplatSurface


def unit(v: np.ndarray) -> np.ndarray:
    return (v / max(float(np.linalg.norm(v)), 1e-12)).astype(np.float32)


def _needs_mean(run: Run) -> bool:
    """Whether the mode or the fusion needs the mean feature of all the drone images."""
    cfg, plan = run.cfg, run.plan
    return plan.mean_query or (
        plan.reconstructs and (cfg.initial == "mean" or cfg.drone_candidates
                               or cfg.fallback == "rrf")
    )


def drone_features(run: Run, extractor: Extractor, images: list[Path],
                   early: EarlyDroneFeatures | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """f_0 (one drone image, drawn with the seed, or their mean) and the drone images' mean
    feature when a mode or the fusion needs it; ``early``: rows extracted beside SfM."""
    cfg, plan = run.cfg, run.plan
    t0 = time.perf_counter()
    f0_index = int(np.random.default_rng(cfg.seed).integers(len(images)))
    rows = None
    if _needs_mean(run):
        rows = early.rows(images) if early is not None else None
        if rows is None:
            rows = extractor.extract([read_rgb(p) for p in images])
    drone_mean = None if rows is None else unit(rows.mean(axis=0))
    if drone_mean is not None and (plan.mean_query or cfg.initial == "mean"):
        query = drone_mean
    elif rows is not None:  # f_0 is one of the rows already extracted
        query = rows[f0_index]
    else:
        query = extractor.extract([read_rgb(images[f0_index])])[0]
    run.timings["drone_features_s"] = time.perf_counter() - t0
    return query, drone_mean


class EarlyDroneFeatures:
    """The drone images' global features extracted in a thread while SfM maps: COLMAP and the
    extractors' OpenCV / torch kernels release the GIL, and mapping leaves a core idle, where
    SfM's extraction and matching did not (bench/README.md "Drone features beside mapping").
    ``start`` is the reconstruction's ``beside_mapping`` hook; ``rows`` picks the images SfM
    registered. A context manager: leaving it waits for the thread."""

    def __init__(self, run: Run, extractor: Extractor) -> None:
        self.run, self.extractor = run, extractor
        self._pool: ThreadPoolExecutor | None = None
        self._future: Future[np.ndarray] | None = None
        self._index: dict[Path, int] = {}

    def start(self, images: list[Path]) -> None:
        if self._future is not None or not _needs_mean(self.run):
            return
        self._index = {Path(p).resolve(): i for i, p in enumerate(images)}
        # Decoded here, not in the thread: a failed SfM ingests the folder again for its
        # fallback while the thread would still be reading it.
        pixels = [read_rgb(p) for p in images]
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="drone-features")
        self._future = self._pool.submit(self._extract, pixels)

    def _extract(self, pixels: list[np.ndarray]) -> np.ndarray:
        t0 = time.perf_counter()
        rows = self.extractor.extract(pixels)
        self.run.timings["drone_features_beside_sfm_s"] = time.perf_counter() - t0
        return rows

    def rows(self, images: list[Path]) -> np.ndarray | None:
        """The features of ``images`` (their errors raised here), or None when they were not
        all among the images extracted early."""
        if self._future is None:
            return None
        rows = self._future.result()
        idx = [self._index.get(Path(p).resolve()) for p in images]
        if any(i is None for i in idx):
            return None
        return rows[np.asarray(idx, dtype=np.int64)]

    def __enter__(self) -> EarlyDroneFeatures:
        return self

    def __exit__(self, *exc: object) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)


def retrieve_from_drone_images(run: Run, tiles: GalleryTiles, query: np.ndarray,
                               drone_mean: np.ndarray | None) -> LocalizationResult:
    """Retrieval with f_0 alone; the fix is the top tile's centre."""
    cfg = run.cfg
    # Without a reconstruction the drone images are all the evidence: their mean when f0 is.
    fallback_mode = "mean" if drone_mean is not None and query is drone_mean else "single"
    mode = fallback_mode if run.plan.reconstructs else run.plan.name
    run.report("retrieving", 0.0, {"iteration": 0})
    hits = tiles.search(query[None], cfg.ranking_size)[0]
    run.iterations.append(IterationRecord(0, scores(hits)))
    location = None
    if hits and (ref := tiles.georef(hits[0].tile_id)) is not None:
        location = locate((0.0, 0.0), None, ref, (cfg.render_size, cfg.render_size))
    run.report("retrieving", 1.0, {"iteration": 0})
    return run.result(mode, hits, location)


def initial_state(
    run: Run, record: SceneRecord, renderer: SplatRenderer, extractor: Extractor,
    tiles: GalleryTiles, query: np.ndarray, drone_mean: np.ndarray | None,
) -> tuple[IterationState, list[Hit], list[GroundMosaic]]:
    """Render at T_0, e_0 (Eq. 8) and its ranking: the refinement's state 0; also the drone
    images' own ranking (candidates and fusion) and the companion renderers (the ground
    mosaic) whose views are verified beside the splats'."""
    cfg = run.cfg
    render0 = renderer.render(record.camera)
    save_png(run.work_dir / "renders" / "T0.png", render0.image)
    fr = extractor.extract([render0.image])[0]
    e0 = initial_scene_feature(query, fr)
    ranking0 = tiles.search(e0[None], cfg.ranking_size)[0]
    drone_ranking = (
        tiles.search(drone_mean[None], cfg.ranking_size)[0] if drone_mean is not None else []
    )
    full = run.plan.verifies  # only refinement and its re-rank verify the T=0 state
    extra = drone_ranking[: cfg.top_k] if full and cfg.drone_candidates else []
    if full and cfg.render_candidates:
        extra += tiles.search(unit(fr)[None], cfg.top_k)[0]
    factors = cfg.refinement().extent_factors
    companions = []
    if full and cfg.ground_mosaic:
        surface = SplatSurface(renderer.model, record.camera.frame) if cfg.orthophoto else None
        companions = [ground_mosaic(record, cfg.render_size, surface)]
    views = wider_views(record.camera, renderer, factors) if full else []
    mosaic_path = None
    for mosaic in companions:
        m0 = mosaic.render(record.camera)
        mosaic_path = "renders/T0_mosaic.png"
        save_png(run.work_dir / mosaic_path, m0.image)
        views += [(record.camera, m0), *wider_views(record.camera, mosaic, factors)]
    state0 = IterationState(
        0, record.camera, render0, e0, ranking0,
        views=views,
        extra=extra,
        centre_xy=record.camera.world_to_plane(scene_centre(record)[0][None])[0, :2],
    )  # fmt: skip
    run.iterations.append(IterationRecord(0, scores(ranking0), {}, record.camera.to_json(),
                                          "renders/T0.png", mosaic_path=mosaic_path))
    return state0, drone_ranking, companions


def refine_scene(run: Run, state0: IterationState, renderer: SplatRenderer,
                 extractor: Extractor, tiles: GalleryTiles, cache: TileFeatureCache,
                 companions: Sequence[SceneRenderer] = ()) -> list[IterationState]:
    """Iterative refinement (Eq. 9–11) in ``full`` mode; each iteration's render (and ground
    mosaic) is saved and recorded. Returns every state, T=0 first."""
    cfg = run.cfg
    if not run.plan.verifies or cfg.iterations <= 0:
        return [state0]

    def on_iteration(state: IterationState) -> None:
        path = f"renders/T{state.iteration}.png"
        save_png(run.work_dir / path, state.render.image)
        mosaic = next((r for c, r in state.views if r.source == "mosaic" and c is state.camera),
                      None)
        mosaic_path = None
        if mosaic is not None:
            mosaic_path = f"renders/T{state.iteration}_mosaic.png"
            save_png(run.work_dir / mosaic_path, mosaic.image)
        run.iterations.append(IterationRecord(
            state.iteration, scores(state.ranking), state.inliers, state.camera.to_json(),
            path, accepted=list(state.accepted), mosaic_path=mosaic_path,
        ))
        run.report("retrieving", state.iteration / cfg.iterations, {"iteration": state.iteration})

    return refine(state0, renderer, extractor, tiles, cfg.refinement(), cache, on_iteration,
                  companions)


def match_pictures(run: Run, states: Sequence[IterationState], tiles: GalleryTiles) -> None:
    """Each recorded iteration's verification drawn (:func:`verification_pictures`)."""
    size = run.cfg.render_size
    matching = run.cfg.refinement().matching
    for state in states:
        k = state.iteration
        if k < len(run.iterations) and run.iterations[k].iteration == k:
            run.iterations[k] = verification_pictures(
                state, run.iterations[k], lambda t: tiles.tile_image(t, size), run.work_dir,
                matching)


def final_ranking(run: Run, final: IterationState, tiles: GalleryTiles,
                  cache: TileFeatureCache,
                  drone_ranking: list[Hit]) -> tuple[IterationState, list[Verification]]:
    """The last state's ranking, re-ranked by verified inliers (``full`` mode) or fused with
    the drone images' ranking (``fallback="rrf"``); the verifications it made."""
    cfg = run.cfg
    checks: list[Verification] = []
    fallback = (
        fuse_rankings([final.ranking, drone_ranking])
        if cfg.fallback == "rrf" and drone_ranking
        else None
    )
    if run.plan.verifies and cfg.rerank == "inliers":
        ranking, inl, checks = rerank_by_inliers(final, tiles, cache, cfg.refinement(), fallback)
        final = replace(final, ranking=ranking, inliers=inl)
        run.notes.append("final ranking: tiles verified against the last render first (by inliers)")
    elif fallback is not None:
        final = replace(final, ranking=fallback[: cfg.ranking_size])
    return final, checks


def ground_mosaic(record: SceneRecord, size: int,
                  surface: SplatSurface | None = None) -> GroundMosaic:
    return GroundMosaic(
        [MosaicView(read_rgb(v.path), v.viewmat, v.K) for v in record.views], size,
        surface=surface,
    )
