"""Structure from motion (paper §III-A.2): COLMAP via pycolmap 4.2.1.

SIFT extraction into a database with one shared camera (a folder from one drone), matching of
all pairs, of sequence neighbours, or of the pairs predicted to overlap (worker.sfm_pairs),
incremental mapping, and the largest model kept. PINHOLE is the default camera model so the
exported K is undistorted and the splat trainer can use it as is. Any failure is a
:class:`SfMFailure` with a reason, so the pipeline can fall back to the paper's single-image path.
"""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from worker import sfm_opencv, sfm_pairs
from worker.errors import ReconstructionError
from worker.images import image_files
from worker.options import DEFAULTS
from worker.sfm_model import CameraView, export_points, export_views

log = logging.getLogger(__name__)


class SfMFailure(ReconstructionError):
    """Reconstruction is impossible or unusable; ``reason`` says why, ``stats`` what was seen."""

    def __init__(self, reason: str, **stats: object) -> None:
        self.reason = reason
        self.stats = stats
        extra = ", ".join(f"{k}={v}" for k, v in stats.items())
        super().__init__(reason + (f" ({extra})" if extra else ""))


@dataclass(frozen=True)
class SfMConfig:
    # Square pixels: one focal. Free fx, fy let weak synthetic/aerial geometry drift anisotropic.
    camera_model: Literal["PINHOLE", "SIMPLE_PINHOLE"] = "SIMPLE_PINHOLE"
    single_camera: bool = True  # one drone, one camera: share intrinsics
    max_image_size: int = 1600  # SIFT working size
    max_num_features: int = 8192
    # "overlap": the pairs a coarse match predicts to overlap (worker.sfm_pairs), any order.
    # "auto": those up to exhaustive_max_images (24 real University-1652 views: SfM 24 % faster,
    # true-tile inliers as exhaustive's), sequential above (fewer pairs for an ordered flight).
    matcher: Literal["auto", "exhaustive", "sequential", "overlap"] = DEFAULTS["sfm_pairs"]
    exhaustive_max_images: int = 40
    sequential_overlap: int = 12  # quadratic: partners i+1, i+2, i+4, ... (237 pairs at 50 views)
    overlap_features: int = 512  # per image, for the coarse match
    overlap_neighbors: int = 6  # per image; 10: SfM 31 % slower on the real buildings, same inliers
    min_images: int = 3  # below this SfM is not attempted
    min_registered: int = 3
    min_registered_ratio: float = 0.3  # of the input images
    min_points: int = 100
    # Degenerate-geometry guard: a collapsed model usually shows up as an absurd focal length
    # (e.g. 48 px for a 256 px image with a 55 deg lens) or a strongly anisotropic one.
    focal_range_rel: tuple[float, float] = (0.3, 5.0)  # focal / max(width, height)
    max_focal_anisotropy: float = 1.25  # max(fx, fy) / min(fx, fy)
    # Small, sparse or shallow flights: COLMAP's defaults (SIFT peak 0.0067, an initial pair of
    # >= 100 inliers at >= 16 deg, 30 inliers per new image) register too few of their views;
    # these values register them all (bench/modes.py --suite: bench/README.md, "SfM").
    sift_peak_threshold: float = 0.003  # weaker SIFT peaks kept: more features on small images
    # Whose SIFT finds the features COLMAP matches and maps (worker.options' sfm_sift):
    # "colmap" (its own, on the images upsampled 2x: first octave -1, COLMAP's default),
    # "colmap-native" (its own at the images' size: 4x faster, but on the real 512 px
    # University-1652 buildings the splats then verified 20-60 % fewer true-tile inliers) or
    # "opencv" (OpenCV's, also upsampled: extraction ~3x faster, SfM ~25 % at 512 px, and 4-20 %
    # fewer true-tile inliers on those buildings; bench/README.md "SfM").
    sift: Literal["colmap", "colmap-native", "opencv"] = DEFAULTS["sfm_sift"]
    # Descriptors per keypoint, one per dominant gradient orientation (COLMAP's SIFT option).
    # 1 (with ba_global_ratio 1.4): SfM 5-20 % faster on the real University-1652 buildings,
    # 15 % fewer 3-D points and the same true-tile inliers over two rounds (bench/README.md
    # "SfM"); COLMAP's default is 2.
    sift_max_orientations: int = 1
    # COLMAP's incremental mapper runs a global bundle adjustment each time the model grew by
    # this factor in images or in points (its default 1.1); the last one runs regardless.
    ba_global_ratio: float = 1.4
    # Re-match along the verified two-view geometry: "always", "never", or "retry" (match
    # unguided, and only if that model leaves a view unregistered match again guided and map
    # anew). On CPU guided matching is a brute-force pass per pair: at 512 px (8192 features)
    # it was 146 of a 177 s SfM, while small images need it to register every view
    # (bench/sfm_options.py; bench/README.md "SfM").
    guided_matching: Literal["always", "never", "retry"] = "retry"
    init_min_num_inliers: int = 50  # initial image pair
    init_min_tri_angle_deg: float = 8.0  # initial image pair
    abs_pose_min_num_inliers: int = 15  # to register a further image
    min_num_matches: int = 10  # for an image pair to count as overlapping
    num_threads: int = 2
    seed: int = 0  # COLMAP's random seed (RANSAC), for repeatable models
    colmap_log_level: int = 1  # glog minloglevel while running: 0 info, 1 warnings, 2 errors


@dataclass
class SfMResult:
    model_dir: Path
    image_dir: Path
    registered: int
    total: int
    num_points: int
    mean_reproj_error: float
    matcher: str
    elapsed_s: float
    first_octave: int  # COLMAP's first SIFT octave: -1 the images were upsampled 2x
    reconstruction: object = field(repr=False)  # pycolmap.Reconstruction

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        return export_points(self.reconstruction)

    def views(self) -> list[CameraView]:
        return export_views(self.reconstruction, self.image_dir)

    def summary(self) -> dict[str, object]:
        return {
            "registered": self.registered,
            "total": self.total,
            "num_points": self.num_points,
            "mean_reproj_error_px": self.mean_reproj_error,
            "matcher": self.matcher,
            "sift_first_octave": self.first_octave,
            "elapsed_s": round(self.elapsed_s, 3),
        }


def choose_matcher(n_images: int, cfg: SfMConfig, pruned: bool = True) -> str:
    """The matcher for ``n_images``; with ``pruned`` False never "overlap" (its fallback)."""
    every_pair = "exhaustive" if n_images <= cfg.exhaustive_max_images else "sequential"
    matcher = cfg.matcher
    if matcher == "auto":
        matcher = "overlap" if every_pair == "exhaustive" else "sequential"
    return every_pair if matcher == "overlap" and not pruned else matcher


def run_sfm(
    image_dir: Path,
    work_dir: Path,
    cfg: SfMConfig | None = None,
    image_names: list[str] | None = None,
    on_mapping: Callable[[], object] | None = None,
) -> SfMResult:
    """Stage function: reconstruct the images in ``image_dir`` (all, or ``image_names`` in
    sequence order) into ``work_dir/{database.db, sparse/}``; returns the largest model.
    ``on_mapping()`` is called once, as COLMAP's incremental mapping first starts: extraction
    and matching keep both cores busy, mapping mostly one (work can run beside it)."""
    import pycolmap

    cfg = cfg or SfMConfig()
    log.info("sfm %s -> %s with %s", image_dir, work_dir, cfg)
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = cfg.colmap_log_level
    try:
        return _run_sfm(pycolmap, Path(image_dir), Path(work_dir), cfg, image_names, on_mapping)
    finally:
        pycolmap.logging.minloglevel = previous


def _run_sfm(
    pycolmap: object, image_dir: Path, work_dir: Path, cfg: SfMConfig,
    image_names: list[str] | None, on_mapping: Callable[[], object] | None = None,
) -> SfMResult:
    t0 = time.perf_counter()
    names = image_names or [p.name for p in image_files(image_dir)]
    if len(names) < cfg.min_images:
        raise SfMFailure(
            f"{len(names)} image(s): multi-view reconstruction needs >= {cfg.min_images}",
            total=len(names),
        )
    db, sparse = _fresh_workspace(work_dir)
    octave = 0 if cfg.sift == "colmap-native" else -1
    _extract(pycolmap, db, image_dir, names, cfg, octave)
    hook = [on_mapping]

    def match_and_map(guided: bool, matcher: str) -> tuple[str, int, Any]:
        matcher = _match(pycolmap, db, cfg, guided, matcher)
        if (call := hook.pop() if hook else None) is not None:  # once, not again on a retry
            call()
        models = _map(pycolmap, db, image_dir, sparse, len(names), cfg)
        return (matcher, *max(models.items(), key=lambda kv: kv[1].num_reg_images()))

    guided = cfg.guided_matching == "always"
    try:
        # COLMAP splits a pair list's lines at spaces: names with one match every pair.
        pruned = not any(" " in n for n in names)
        matcher, best_id, rec = match_and_map(guided, choose_matcher(len(names), cfg, pruned))
        complete = rec.num_reg_images() == len(names)
    except SfMFailure:
        if cfg.guided_matching != "retry":
            raise
        complete = False
    if not complete and cfg.guided_matching == "retry":
        log.info("sfm: unguided matching left views unregistered; matching again guided")
        _clear_matches(pycolmap, db)
        shutil.rmtree(sparse)
        sparse.mkdir()
        guided = True
        # Pruned pairs may be what left the view out: the retry matches every pair it would
        # have matched without the coarse prediction.
        matcher, best_id, rec = match_and_map(guided, choose_matcher(len(names), cfg, pruned=False))
    _check_model(rec, len(names), cfg)
    model_dir = _keep_model(rec, work_dir, sparse)
    res = SfMResult(
        model_dir=model_dir,
        image_dir=image_dir,
        registered=rec.num_reg_images(),
        total=len(names),
        num_points=rec.num_points3D(),
        mean_reproj_error=float(rec.compute_mean_reprojection_error()),
        matcher=matcher + (" guided" if guided else ""),
        elapsed_s=time.perf_counter() - t0,
        first_octave=octave,
        reconstruction=rec,
    )
    log.info("sfm done: %s (model %s)", res.summary(), best_id)
    return res


def _fresh_workspace(work_dir: Path) -> tuple[Path, Path]:
    """An empty COLMAP database path and ``sparse/`` folder under ``work_dir``."""
    work_dir.mkdir(parents=True, exist_ok=True)
    db = work_dir / "database.db"
    db.unlink(missing_ok=True)
    (work_dir / "pairs.txt").unlink(missing_ok=True)  # an earlier run's predicted pairs
    sparse = work_dir / "sparse"
    if sparse.exists():
        shutil.rmtree(sparse)
    sparse.mkdir()
    return db, sparse


def _extract(pycolmap: Any, db: Path, image_dir: Path, names: list[str], cfg: SfMConfig,
             octave: int) -> None:
    """SIFT features of every image into the database (cameras, rigs, frames and images too)."""
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = cfg.camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = cfg.max_image_size
    extraction.num_threads = cfg.num_threads
    extraction.sift.max_num_features = cfg.max_num_features
    extraction.sift.peak_threshold = cfg.sift_peak_threshold
    extraction.sift.first_octave = octave
    extraction.sift.max_num_orientations = cfg.sift_max_orientations
    if cfg.sift == "opencv":  # COLMAP registers the images from thumbnails, at their full size
        extraction.max_image_size = 32
    pycolmap.extract_features(
        db,
        image_dir,
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE if cfg.single_camera else pycolmap.CameraMode.AUTO,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    if cfg.sift == "opencv":
        found = sfm_opencv.opencv_features(image_dir, names, cfg.num_threads,
                                           cfg.max_image_size, cfg.max_num_features,
                                           cfg.sift_peak_threshold)
        sfm_opencv.write_features(pycolmap, db, found)


def _match(pycolmap: Any, db: Path, cfg: SfMConfig, guided: bool, matcher: str) -> str:
    """Feature matches: all pairs, sequence neighbours or the predicted pairs; the matcher."""
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = cfg.num_threads
    matching.guided_matching = guided
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
    elif matcher == "overlap":
        chosen = sfm_pairs.database_pairs(pycolmap, db, cfg.overlap_features,
                                          cfg.overlap_neighbors)
        pairs = db.parent / "pairs.txt"
        pairs.write_text("".join(f"{a} {b}\n" for a, b in chosen))
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = str(pairs)
        pycolmap.match_image_pairs(db, matching_options=matching, pairing_options=pairing,
                                   device=pycolmap.Device.cpu)
    else:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = cfg.sequential_overlap
        pairing.quadratic_overlap = True
        pycolmap.match_sequential(
            db, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu
        )
    return matcher


def _clear_matches(pycolmap: Any, db: Path) -> None:
    """Drop the matches and two-view geometries (COLMAP skips pairs it has matched)."""
    database = pycolmap.Database.open(str(db))
    try:
        database.clear_two_view_geometries()
        database.clear_matches()
    finally:
        database.close()


def _map(pycolmap: Any, db: Path, image_dir: Path, sparse: Path, n_images: int,
         cfg: SfMConfig) -> dict[int, Any]:
    """Incremental mapping into ``sparse/``: the models it made (at least one)."""
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = cfg.num_threads
    opts.random_seed = cfg.seed
    opts.min_model_size = cfg.min_registered
    opts.min_num_matches = cfg.min_num_matches
    opts.mapper.init_min_num_inliers = cfg.init_min_num_inliers
    opts.mapper.init_min_tri_angle = cfg.init_min_tri_angle_deg
    opts.mapper.abs_pose_min_num_inliers = cfg.abs_pose_min_num_inliers
    opts.multiple_models = True
    opts.ba_global_frames_ratio = cfg.ba_global_ratio
    opts.ba_global_points_ratio = cfg.ba_global_ratio
    try:
        models = pycolmap.incremental_mapping(db, image_dir, sparse, options=opts)
    except Exception as exc:  # COLMAP raises plain runtime errors on degenerate input
        raise SfMFailure(f"incremental mapping failed: {exc}", total=n_images) from exc
    if not models:
        raise SfMFailure(
            "no initial image pair could be reconstructed (too little overlap or texture, "
            "or pure rotation)",
            total=n_images,
        )
    return models


def _check_model(rec: Any, n_images: int, cfg: SfMConfig) -> None:
    """Refuse a largest model that registered too few images, has too few points or an
    implausible focal length (degenerate geometry)."""
    registered = rec.num_reg_images()
    n_pts = rec.num_points3D()
    if registered < max(cfg.min_registered, cfg.min_registered_ratio * n_images):
        raise SfMFailure("too few images registered in the largest model",
                         registered=registered, total=n_images)
    if n_pts < cfg.min_points:
        raise SfMFailure("degenerate model: too few 3D points", points=n_pts, total=n_images)
    for cam in rec.cameras.values():
        fx, fy = float(cam.focal_length_x), float(cam.focal_length_y)
        rel = max(fx, fy) / max(cam.width, cam.height)
        lo, hi = cfg.focal_range_rel
        if not lo <= rel <= hi or max(fx, fy) / min(fx, fy) > cfg.max_focal_anisotropy:
            raise SfMFailure(
                "degenerate geometry: implausible focal length in the largest model",
                fx=round(fx, 1), fy=round(fy, 1), registered=registered, total=n_images,
            )


def _keep_model(rec: Any, work_dir: Path, sparse: Path) -> Path:
    """Keep only the chosen model, at a fixed path (``work_dir/model``)."""
    model_dir = work_dir / "model"
    if model_dir.exists():
        shutil.rmtree(model_dir)
    model_dir.mkdir()
    rec.write(model_dir)
    shutil.rmtree(sparse, ignore_errors=True)
    return model_dir
