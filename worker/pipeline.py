"""Localize one scene end to end: the stage chain of paper §III, one plain function.

    ingest → SfM → ground plane → virtual camera T_0 (Eq. 7) → 3DGS training → render at T_0
    → e_0 (Eq. 8) → retrieval → iterative refinement (Eq. 9–11) → metric geo-fix

The same call serves the CLI (`geoloc localize`), the Celery job runner and the evaluation harness.
Modes reproduce the ablation of the paper's Table III: ``single`` (one drone image), ``mean`` (mean
of the drone images' features, the AnyLoc-style baseline), ``render`` (e_0 at T=0) and ``full``
(iterative). When SfM fails (too few images, nothing registers, degenerate geometry) the scene falls
back to the paper's single-image path and says so in ``notes``.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, make_dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from worker.errors import ReconstructionError, StageError
from worker.gallery.local_features import TileRecipe
from worker.geo import distance_m
from worker.ground_mosaic import GroundMosaic, MosaicView
from worker.ingest import IngestConfig, IngestError, ingest_images
from worker.localize.geofix import TileGeoRef, combine, convergence_point, locate
from worker.localize.ground_consensus import containing_tile
from worker.localize.initial_feature import initial_scene_feature
from worker.localize.matching_verification import (
    LocalFeatures,
    MatchingConfig,
    TileFeatureCache,
    extract_local_features,
    match_features,
    tile_view,
)
from worker.localize.refinement import (
    Hit,
    IterationState,
    RefinementConfig,
    Render,
    Verification,
    fuse_rankings,
    refine,
    rerank_by_inliers,
    wider_views,
)
from worker.options import DEFAULTS, MODES, OPTIONS, PRESETS, resolve
from worker.result import GeoFix, IterationRecord, LocalizationResult, TileScore
from worker.scene import SPLATS_RELPATH, SceneRecord, reconstruct_scene
from worker.sfm import SfMConfig, SfMFailure
from worker.surface import SplatSurface
from worker.virtual_camera import VirtualCamera

log = logging.getLogger(__name__)

Progress = Callable[[str, float, dict], Any]
__all__ = ["MODES", "PRESETS", "PipelineConfig", "PipelineError", "localize_scene"]


class PipelineError(StageError):
    """The scene cannot be localized; the message is the reason stored with the job."""


class _PipelineConfigMethods:
    """What ``PipelineConfig`` adds to its fields, which ``worker.options.OPTIONS`` defines."""

    @classmethod
    def from_options(cls, options: dict[str, Any] | None) -> PipelineConfig:
        """Validated config from a job's JSON options; unknown keys are an error, not ignored.

        Defaults, then the preset's values, then the given ones (``None``: not given); every
        value is checked by its row of ``worker.options.OPTIONS`` (``OptionError``, a
        ``ValueError``, names the option and what it accepts).
        """
        return cls(**resolve(options))  # type: ignore[call-arg]

    def refinement(self) -> RefinementConfig:
        return RefinementConfig(
            iterations=self.iterations,
            top_k=self.top_k,
            interpolation=self.interpolation,
            lambda_s=self.lambda_s,
            fusion=self.fusion,
            matching=MatchingConfig(
                min_inliers=self.min_inliers, clahe=self.match_clahe, mutual=self.match_mutual,
                ratio=self.match_ratio, tile_blur=self.match_tile_blur,
                pool_views=self.match_pool_views, guided_k=self.match_guided_k,
                frame_check=self.match_frame_check,
            ),
            render_size=self.render_size,
            ranking_size=self.ranking_size,
            extent_factors=tuple(self.extent_factors),
            margin=self.margin,
            centre_window=self.centre_window or None,  # 0: off
        )


# The fields, their types and defaults come from the options table (each option defined once);
# ``splat_iterations`` / ``splat_max_gaussians`` hold None for "auto" (the trainer's own) and
# ``splat_max_gaussians`` 0 for "no budget".
PipelineConfig = make_dataclass(
    "PipelineConfig",
    [(o.name, o.python_type, field(default=DEFAULTS[o.name])) for o in OPTIONS],
    bases=(_PipelineConfigMethods,),
    frozen=True,
)
PipelineConfig.__module__ = __name__


class GalleryTiles:
    """The FAISS gallery seen through the refinement's ``TileGallery`` interface."""

    def __init__(self, gallery: Any, prior: dict[str, float] | None = None) -> None:
        self.gallery = gallery
        self.prior = prior
        self._images: dict[tuple[str, int], np.ndarray] = {}
        self._refs: dict[str, TileGeoRef | None] = {}
        self._footprints: list[tuple[str, TileGeoRef]] | None = None

    def _near_prior(self, meta: dict[str, Any]) -> bool:
        p = self.prior
        assert p is not None
        if meta.get("lat") is None or meta.get("lon") is None:
            return False  # a tile we cannot place cannot be inside the search area
        return distance_m(p["lat"], p["lon"], meta["lat"], meta["lon"]) <= p["radius_m"]

    def search(self, vectors: np.ndarray, k: int) -> list[list[Hit]]:
        if self.prior is None:
            rows = self.gallery.search(vectors, k)
            return [[Hit(h.tile_id, h.score) for h in row] for row in rows]
        # Over-fetch, then keep the tiles inside the prior's radius.
        rows = self.gallery.search(vectors, min(len(self.gallery), max(20 * k, 1000)))
        return [
            [Hit(h.tile_id, h.score) for h in row if self._near_prior(h.metadata)][:k]
            for row in rows
        ]

    def vectors_of(self, tile_ids: Sequence[str]) -> np.ndarray:
        return self.gallery.vectors_of(list(tile_ids))

    def tile_image(self, tile_id: str, size: int) -> np.ndarray:
        key = (tile_id, size)
        if key not in self._images:
            path = self.gallery.image_path(tile_id)
            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if bgr is None:
                raise PipelineError(f"gallery tile {tile_id}: cannot read {path}")
            self._images[key] = tile_view(bgr[..., ::-1], size)
        return self._images[key]

    def tile_features(self, tile_id: str, size: int, config: MatchingConfig) -> LocalFeatures:
        # Made once by `geoloc index-gallery` when the gallery holds this recipe's, else now.
        stored = self.gallery.tile_features(tile_id, TileRecipe.of(size, config))
        if stored is not None:
            return stored
        return extract_local_features(self.tile_image(tile_id, size), None, config, tile=True)

    def georef(self, tile_id: str) -> TileGeoRef | None:
        # Verification asks for the same candidates at every iteration: one read each.
        if tile_id not in self._refs:
            self._refs[tile_id] = _georef(self.gallery.metadata(tile_id))
        return self._refs[tile_id]

    def containing(self, lat: float, lon: float) -> str | None:
        """The tile whose footprint holds (lat, lon) nearest its middle, of the whole gallery
        (or of the prior's area; read once per query)."""
        if self._footprints is None:
            self._footprints = [
                (t, ref) for t, m in self.gallery.all_metadata().items()
                if (self.prior is None or self._near_prior(m)) and (ref := _georef(m))
            ]
        return containing_tile((lat, lon), self._footprints)


def _georef(meta: dict[str, Any]) -> TileGeoRef | None:
    return TileGeoRef.from_row(meta.get("lat"), meta.get("lon"), meta.get("extent_m"),
                               meta.get("rotation"))


class SplatRenderer:
    """Orthographic renders of a trained splat model at a virtual camera."""

    def __init__(self, model: Any, size: int) -> None:
        self.model, self.size = model, size

    def render(self, camera: VirtualCamera) -> Render:
        import torch

        with torch.no_grad():
            viewmat = torch.tensor(camera.to_viewmat(), dtype=torch.float32)
            K = torch.tensor(camera.K(self.size, self.size), dtype=torch.float32)
            img, alpha, _ = self.model.render(viewmat, K, self.size, self.size, "ortho")
        rgb = (img.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
        return Render(rgb, alpha[..., 0].numpy() > 0.5)


def _read_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise PipelineError(f"cannot read image {path}")
    return np.ascontiguousarray(bgr[..., ::-1])


def _save_png(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), rgb[..., ::-1]):
        raise PipelineError(f"cannot write {path}")


def _unit(v: np.ndarray) -> np.ndarray:
    return (v / max(float(np.linalg.norm(v)), 1e-12)).astype(np.float32)


def _scores(hits: list[Hit]) -> list[TileScore]:
    return [TileScore(h.tile_id, float(h.score)) for h in hits]


@dataclass
class _Run:
    """What every stage of one ``localize_scene`` call shares: the config, where artefacts go,
    the progress callback, and the timings, notes and per-iteration records it builds up."""

    cfg: PipelineConfig
    work_dir: Path
    report: Progress
    device: str
    timings: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    iterations: list[IterationRecord] = field(default_factory=list)

    def result(self, mode: str, ranking: list[Hit], location: GeoFix | None) -> LocalizationResult:
        return LocalizationResult(mode, _scores(ranking), location, self.iterations,
                                  self.timings, self.notes)


def localize_scene(
    images_dir: Path,
    work_dir: Path,
    options: dict[str, Any] | PipelineConfig | None,
    progress: Progress | None = None,
    *,
    gallery: Any,
    extractor: Any | None = None,
    device: str = "cpu",
    threads: int | None = None,
) -> LocalizationResult:
    """Localize the drone images in ``images_dir`` (folder or zip) against ``gallery``.

    Artefacts go under ``work_dir``: ``recon/`` (working images, COLMAP model, scene record,
    splats) and ``renders/T<t>.png``; render paths in the result are relative to ``work_dir``.
    ``progress(stage, fraction, detail)`` reports "reconstructing", "training" and "retrieving".
    ``gallery``: the indexed tiles (``worker.gallery.Gallery``); ``extractor``: defaults to the
    one that built it. ``device``: where the splats train (``cpu``, ``cuda``; CUDA trains
    through gsplat). ``threads``: COLMAP's threads (default: SfMConfig's), e.g. the worker's
    share of the cores.
    """
    cfg = options if isinstance(options, PipelineConfig) else PipelineConfig.from_options(options)
    run = _Run(cfg, Path(work_dir), progress or (lambda *_: None), device)
    log.info("localize %s with %s", images_dir, cfg)
    tiles, extractor = _open_gallery(gallery, extractor, cfg)
    sfm_cfg = SfMConfig() if threads is None else SfMConfig(num_threads=threads)
    stamp = _stamp(images_dir, cfg, sfm_cfg, device)
    record, model, images = _reconstruct(run, Path(images_dir), stamp, sfm_cfg)
    query, drone_mean = _drone_features(run, extractor, images)
    if record is None:  # no scene: the drone images are all the evidence (paper §III-A.1)
        return _retrieve_from_drone_images(run, tiles, query, drone_mean)
    if model is None:
        model = _train_splats(record, cfg, run.report, run.timings, device)
        (run.work_dir / "recon" / STAMP_NAME).write_text(json.dumps(stamp))
    renderer = SplatRenderer(model, cfg.render_size)
    run.report("retrieving", 0.0, {"iteration": 0})
    t0 = time.perf_counter()
    state0, drone_ranking, companions = _initial_state(run, record, renderer, extractor, tiles,
                                                       query, drone_mean)
    cache = TileFeatureCache()
    final = _refine(run, state0, renderer, extractor, tiles, cache, companions)
    run.timings["retrieve_s"] = time.perf_counter() - t0
    final, checks = _final_ranking(run, final, tiles, cache, drone_ranking)
    location, final = _geofix(record, final, tiles, cfg, checks)
    run.report("retrieving", 1.0, {"iteration": final.iteration})
    return run.result(cfg.mode, final.ranking, location)


def _open_gallery(gallery: Any, extractor: Any | None,
                  cfg: PipelineConfig) -> tuple[GalleryTiles, Any]:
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


def _reconstruct(run: _Run, images_dir: Path, stamp: dict[str, Any],
                 sfm_cfg: SfMConfig) -> tuple[Any, Any, list[Path]]:
    """Stage 1 (ingest → SfM → ground plane → T_0, Eq. 7): the scene record, the splats of an
    earlier identical run, and the working images. Without a scene (modes ``single`` /
    ``mean``, or a reconstruction that failed) the record is None and only the images remain.
    """
    cfg, recon_dir = run.cfg, run.work_dir / "recon"
    ingest_cfg = IngestConfig(n_views=cfg.views, max_size=cfg.work_size)
    t0 = time.perf_counter()
    run.report("reconstructing", 0.0, {})
    record = model = None
    if cfg.mode in ("render", "full") and cfg.reuse:
        record, model = _reuse(recon_dir, stamp)
        if record is not None:
            run.notes.append("reused the reconstruction and splats of an earlier run")
    if cfg.mode in ("render", "full") and record is None:
        (recon_dir / STAMP_NAME).unlink(missing_ok=True)  # what follows replaces that run
        record = _reconstruct_or_fall_back(images_dir, recon_dir, ingest_cfg, sfm_cfg, run.notes)
    try:
        images = ([v.path for v in record.views] if record is not None
                  else ingest_images(images_dir, recon_dir, ingest_cfg).images)
    except IngestError as exc:
        raise PipelineError(str(exc)) from exc
    run.timings["reconstruct_s"] = time.perf_counter() - t0
    run.report("reconstructing", 1.0, {"images": len(images)})
    return record, model, images


def _reconstruct_or_fall_back(images_dir: Path, recon_dir: Path, ingest_cfg: IngestConfig,
                              sfm_cfg: SfMConfig, notes: list[str]) -> Any:
    """The scene record, or None with a note when the scene cannot be reconstructed (SfM, the
    ground plane or the virtual camera failed): the paper's single-image path takes over."""
    try:
        return reconstruct_scene(images_dir, recon_dir, ingest_cfg, sfm_cfg)
    except ReconstructionError as exc:
        what = "SfM" if isinstance(exc, SfMFailure) else type(exc).__name__
        notes.append(f"{what} failed ({exc}); retrieval from the drone images alone")
        log.warning("%s failed for %s: %s; falling back to one image", what, images_dir, exc)
        return None
    except IngestError as exc:
        raise PipelineError(str(exc)) from exc


def _drone_features(run: _Run, extractor: Any,
                    images: list[Path]) -> tuple[np.ndarray, np.ndarray | None]:
    """f_0 (one drone image, drawn with the seed, or their mean) and the drone images' mean
    feature when a mode or the fusion needs it."""
    cfg = run.cfg
    t0 = time.perf_counter()
    f0_index = int(np.random.default_rng(cfg.seed).integers(len(images)))
    drone_mean = None
    if cfg.mode == "mean" or (
        cfg.mode in ("render", "full") and (cfg.initial == "mean" or cfg.drone_candidates
                                            or cfg.fallback == "rrf")
    ):
        drone_mean = _unit(extractor.extract([_read_rgb(p) for p in images]).mean(axis=0))
    if drone_mean is not None and (cfg.mode == "mean" or cfg.initial == "mean"):
        query = drone_mean
    else:
        query = extractor.extract([_read_rgb(images[f0_index])])[0]
    run.timings["drone_features_s"] = time.perf_counter() - t0
    return query, drone_mean


def _retrieve_from_drone_images(run: _Run, tiles: GalleryTiles, query: np.ndarray,
                                drone_mean: np.ndarray | None) -> LocalizationResult:
    """Retrieval with f_0 alone; the fix is the top tile's centre."""
    cfg = run.cfg
    # Without a reconstruction the drone images are all the evidence: their mean when f0 is.
    fallback_mode = "mean" if drone_mean is not None and query is drone_mean else "single"
    mode = cfg.mode if cfg.mode in ("single", "mean") else fallback_mode
    run.report("retrieving", 0.0, {"iteration": 0})
    hits = tiles.search(query[None], cfg.ranking_size)[0]
    run.iterations.append(IterationRecord(0, _scores(hits)))
    location = None
    if hits and (ref := tiles.georef(hits[0].tile_id)) is not None:
        location = locate((0.0, 0.0), None, ref, (cfg.render_size, cfg.render_size))
    run.report("retrieving", 1.0, {"iteration": 0})
    return run.result(mode, hits, location)


def _initial_state(run: _Run, record: Any, renderer: SplatRenderer, extractor: Any,
                   tiles: GalleryTiles, query: np.ndarray,
                   drone_mean: np.ndarray | None) -> tuple[IterationState, list[Hit], list[Any]]:
    """Render at T_0, e_0 (Eq. 8) and its ranking: the refinement's state 0; also the drone
    images' own ranking (candidates and fusion) and the companion renderers (the ground
    mosaic) whose views are verified beside the splats'."""
    cfg = run.cfg
    render0 = renderer.render(record.camera)
    _save_png(run.work_dir / "renders" / "T0.png", render0.image)
    fr = extractor.extract([render0.image])[0]
    e0 = initial_scene_feature(query, fr)
    ranking0 = tiles.search(e0[None], cfg.ranking_size)[0]
    drone_ranking = (
        tiles.search(drone_mean[None], cfg.ranking_size)[0] if drone_mean is not None else []
    )
    full = cfg.mode == "full"  # only refinement and its re-rank verify the T=0 state
    factors = cfg.refinement().extent_factors
    companions = []
    if full and cfg.ground_mosaic:
        surface = SplatSurface(renderer.model, record.camera.frame) if cfg.orthophoto else None
        companions = [_ground_mosaic(record, cfg.render_size, surface)]
    views = wider_views(record.camera, renderer, factors) if full else []
    for mosaic in companions:
        m0 = mosaic.render(record.camera)
        _save_png(run.work_dir / "renders" / "T0_mosaic.png", m0.image)
        views += [(record.camera, m0), *wider_views(record.camera, mosaic, factors)]
    state0 = IterationState(
        0, record.camera, render0, e0, ranking0,
        views=views,
        extra=drone_ranking[: cfg.top_k] if full and cfg.drone_candidates else [],
        centre_xy=record.camera.world_to_plane(_scene_centre(record)[0][None])[0, :2],
    )  # fmt: skip
    run.iterations.append(
        IterationRecord(0, _scores(ranking0), {}, record.camera.to_json(), "renders/T0.png")
    )
    return state0, drone_ranking, companions


def _refine(run: _Run, state0: IterationState, renderer: SplatRenderer, extractor: Any,
            tiles: GalleryTiles, cache: TileFeatureCache,
            companions: Sequence[Any] = ()) -> IterationState:
    """Iterative refinement (Eq. 9–11) in ``full`` mode; each iteration's render is saved and
    recorded. Returns the last state."""
    cfg = run.cfg
    if cfg.mode != "full" or cfg.iterations <= 0:
        return state0

    def on_iteration(state: IterationState) -> None:
        path = f"renders/T{state.iteration}.png"
        _save_png(run.work_dir / path, state.render.image)
        run.iterations.append(IterationRecord(
            state.iteration, _scores(state.ranking), state.inliers, state.camera.to_json(),
            path, accepted=list(state.accepted),
        ))
        run.report("retrieving", state.iteration / cfg.iterations, {"iteration": state.iteration})

    states = refine(state0, renderer, extractor, tiles, cfg.refinement(), cache, on_iteration,
                    companions)
    return states[-1]


def _final_ranking(run: _Run, final: IterationState, tiles: GalleryTiles,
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
    if cfg.mode == "full" and cfg.rerank == "inliers":
        ranking, inl, checks = rerank_by_inliers(final, tiles, cache, cfg.refinement(), fallback)
        final = replace(final, ranking=ranking, inliers=inl)
        run.notes.append("final ranking: tiles verified against the last render first (by inliers)")
    elif fallback is not None:
        final = replace(final, ranking=fallback[: cfg.ranking_size])
    return final, checks


STAMP_NAME = "pipeline_stamp.json"
UNBOUNDED_GAUSSIANS = 2**62  # the trainer's cap when splat_max_gaussians is 0 ("no budget")


def _stamp(images_dir: Path, cfg: PipelineConfig, sfm_cfg: SfMConfig,
           device: str = "cpu") -> dict[str, Any]:
    """What the reconstruction and splats depend on: same stamp, same result."""
    src = Path(images_dir).resolve()
    files = sorted(p for p in src.rglob("*") if p.is_file()) if src.is_dir() else [src]
    return {
        "source": str(src),
        "files": [[p.name, p.stat().st_size, int(p.stat().st_mtime)] for p in files],
        "views": cfg.views,
        "work_size": cfg.work_size,
        "splat_iterations": cfg.splat_iterations,
        "splat_max_gaussians": cfg.splat_max_gaussians,
        # as JSON reads it back (tuples become lists), so an unchanged stamp compares equal
        # (threads change the speed, not the model)
        "sfm": json.loads(json.dumps({k: v for k, v in asdict(sfm_cfg).items()
                                      if k != "num_threads"})),
        **({} if device == "cpu" else {"device": device}),  # GPU splats differ numerically
    }


def _reuse(recon_dir: Path, stamp: dict[str, Any]) -> tuple[Any, Any]:
    from worker.splat.model import GaussianModel

    path = recon_dir / STAMP_NAME
    splats = recon_dir / SPLATS_RELPATH
    try:
        if not path.is_file() or json.loads(path.read_text()) != stamp or not splats.is_file():
            return None, None
        return SceneRecord.load(recon_dir), GaussianModel.load_ply(splats)
    except (OSError, ValueError, KeyError) as exc:  # a half-written earlier run: redo it
        log.warning("cannot reuse %s (%s); reconstructing again", recon_dir, exc)
        return None, None


def _train_splats(
    record: Any, cfg: PipelineConfig, report: Progress, timings: dict, device: str = "cpu"
) -> Any:
    import torch

    from worker.splat.model import GaussianModel
    from worker.splat.trainer import TrainConfig, TrainView, train

    t0 = time.perf_counter()
    views = [
        TrainView(
            image=_read_rgb(v.path).astype(np.float32) / 255.0,
            viewmat=torch.tensor(v.viewmat, dtype=torch.float32),
            K=torch.tensor(v.K, dtype=torch.float32),
            width=v.width,
            height=v.height,
        )
        for v in record.views
    ]
    # splat_max_gaussians: None is the trainer's per-pixel budget, 0 no budget at all.
    budget = cfg.splat_max_gaussians
    tcfg = TrainConfig(max_gaussians=UNBOUNDED_GAUSSIANS if budget == 0 else budget, device=device)
    if cfg.splat_iterations is not None:
        tcfg = replace(tcfg, iterations=cfg.splat_iterations)
    total = tcfg.iterations
    tcfg = replace(tcfg, log_every=max(1, total // 50))
    report("training", 0.0, {"iterations": total})
    init = GaussianModel.from_points(record.xyz, record.rgb)
    model = train(
        views,
        init,
        tcfg,
        lambda it, loss, n: report(
            "training", it / total, {"iteration": it, "loss": float(loss), "gaussians": n}
        ),
    )
    path = record.job_dir / SPLATS_RELPATH
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save_ply(path)
    timings["train_s"] = time.perf_counter() - t0
    report("training", 1.0, {"gaussians": model.num_gaussians})
    return model


def _ground_mosaic(record: Any, size: int, surface: SplatSurface | None = None) -> GroundMosaic:
    return GroundMosaic(
        [MosaicView(_read_rgb(v.path), v.viewmat, v.K) for v in record.views], size,
        surface=surface,
    )


def _scene_centre(record: Any) -> tuple[np.ndarray, float]:
    """Where the drone views converge (world xyz) and the RMS miss of their axes."""
    centers = np.array([v.center for v in record.views])
    dirs = np.array([v.viewmat[2, :3] for v in record.views])
    try:
        return convergence_point(centers, dirs)
    except ValueError:
        return record.xyz.mean(axis=0), 0.0


def _geofix(
    record: Any,
    final: IterationState,
    tiles: GalleryTiles,
    cfg: PipelineConfig,
    checks: Sequence[Verification] = (),
) -> tuple[GeoFix | None, IterationState]:
    """Scene centre (where the drone views converge) → render pixel → tile → lat/lon; and the
    final state with the tile that contains the fix ranked first.

    Verified alignments that agree on the scene's ground position (a scene across tile
    borders) each carry the centre into their tile and are weighed by inliers, whichever tiles
    they are with. Without a verified alignment the top tile is matched afresh against the
    final render (modes that verify nothing), or only its centre is known and the uncertainty
    says so.
    """
    if not final.ranking:
        return None, final
    size = cfg.render_size
    centre, spread = _scene_centre(record)
    fixes = [(v, ref, _alignment_fix(v.view, v.match, ref, centre, spread, size))
             for v in _agreeing(checks)
             if v.view is not None and (ref := tiles.georef(v.tile_id)) is not None]
    if fixes:
        fix = combine([(f, v.match.inliers) for v, _, f in fixes])
        # The tile that holds the fix, whether or not it verified itself (the scene may show
        # more of a neighbour); the strongest alignment's tile where the map has none.
        top = tiles.containing(fix.lat, fix.lon) or fixes[0][0].tile_id
        rest = [h for h in final.ranking if h.tile_id != top]
        hit = next((h for h in final.ranking if h.tile_id == top), None)
        if hit is None:
            hit = Hit(top, float(tiles.vectors_of([top])[0] @ final.feature))
        return fix, replace(final, ranking=[hit, *rest][: max(len(final.ranking), 1)])
    top_id = final.ranking[0].tile_id
    ref = tiles.georef(top_id)
    if ref is None:
        return None, final
    match = None
    if not checks:
        mcfg = cfg.refinement().matching
        match = match_features(
            extract_local_features(final.render.image, final.render.mask, mcfg),
            extract_local_features(tiles.tile_image(top_id, size), None, mcfg, tile=True),
            mcfg,
        )
        match = match if match.accepted(mcfg) else None
    return _alignment_fix(final.camera, match, ref, centre, spread, size), final


def _agreeing(checks: Sequence[Verification]) -> list[Verification]:
    """The verified alignments that agree with the best-backed one, strongest first."""
    verified = sorted((v for v in checks if v.verified),
                      key=lambda v: (-v.backing, -v.match.inliers))
    if not verified:
        return []
    best = verified[0]
    return [best] + [
        v for v in verified[1:]
        if best.placement is not None and v.placement is not None
        and v.placement.agrees(best.placement)
    ]


def _alignment_fix(cam: VirtualCamera, match: Any, ref: TileGeoRef, centre: np.ndarray,
                   spread: float, size: int) -> GeoFix:
    """The scene centre carried through one render→tile alignment (None: the tile centre)."""
    xy = cam.world_to_plane(centre[None])[0, :2]
    pixel = cam.plane_to_pixel(xy[None], size, size)[0]
    if match is None:
        return locate((float(pixel[0]), float(pixel[1])), None, ref, (size, size))
    return locate((float(pixel[0]), float(pixel[1])), match.similarity, ref, (size, size),
                  match.rms_px, spread * size / cam.extent_w)
