"""Stage 1 of ``localize_scene`` and its splats: ingest → SfM → ground plane → T_0 (Eq. 7) →
3DGS training, or the reconstruction and splats of an earlier identical run (same stamp)."""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from worker.errors import ReconstructionError
from worker.ingest import IngestConfig, IngestError, ingest_images
from worker.localize.run import PipelineError, Progress, Run, read_rgb
from worker.localize.run_config import PipelineConfig
from worker.scene import SPLATS_RELPATH, SceneRecord, reconstruct_scene
from worker.sfm import SfMConfig, SfMFailure

if TYPE_CHECKING:
    from worker.splat.model import GaussianModel
    from worker.splat.trainer import StopFn
    from worker.virtual_camera import VirtualCamera

log = logging.getLogger(__name__)

STAMP_NAME = "pipeline_stamp.json"
UNBOUNDED_GAUSSIANS = 2**62  # the trainer's cap when splat_max_gaussians is 0 ("no budget")


def reconstruct(
    run: Run, images_dir: Path, stamp: dict[str, Any], sfm_cfg: SfMConfig,
    beside_mapping: Callable[[list[Path]], object] | None = None,
) -> tuple[SceneRecord | None, GaussianModel | None, list[Path]]:
    """Stage 1 (ingest → SfM → ground plane → T_0, Eq. 7): the scene record, the splats of an
    earlier identical run, and the working images. Without a scene (modes ``single`` /
    ``mean``, or a reconstruction that failed) the record is None and only the images remain.
    ``beside_mapping``: told the working images as SfM's mapping starts (not where SfM
    fails before it, nor when the reconstruction is reused).
    """
    cfg, recon_dir = run.cfg, run.work_dir / "recon"
    ingest_cfg = IngestConfig(n_views=cfg.views, max_size=cfg.work_size)
    t0 = time.perf_counter()
    run.report("reconstructing", 0.0, {})
    record: SceneRecord | None = None
    model: GaussianModel | None = None
    if run.plan.reconstructs and cfg.reuse:
        record, model = reuse(recon_dir, stamp)
        if model is not None:
            run.notes.append("reused the reconstruction and splats of an earlier run")
        elif record is not None:
            run.notes.append("reused the reconstruction of an earlier run; splat settings "
                             "differ, so the splats are trained again")
            # Until the new splats are saved, the folder's splats match no settings.
            (recon_dir / STAMP_NAME).write_text(json.dumps(
                {**stamp, **dict.fromkeys(SPLAT_KEYS, "training")}))
    if run.plan.reconstructs and record is None:
        (recon_dir / STAMP_NAME).unlink(missing_ok=True)  # what follows replaces that run
        record = _reconstruct_or_fall_back(images_dir, recon_dir, ingest_cfg, sfm_cfg, run.notes,
                                           beside_mapping)
    try:
        images = ([v.path for v in record.views] if record is not None
                  else ingest_images(images_dir, recon_dir, ingest_cfg).images)
    except IngestError as exc:
        raise PipelineError(str(exc)) from exc
    run.timings["reconstruct_s"] = time.perf_counter() - t0
    run.report("reconstructing", 1.0, {"images": len(images)})
    return record, model, images


def _reconstruct_or_fall_back(
    images_dir: Path, recon_dir: Path, ingest_cfg: IngestConfig, sfm_cfg: SfMConfig,
    notes: list[str], beside_mapping: Callable[[list[Path]], object] | None = None,
) -> SceneRecord | None:
    """The scene record, or None with a note when the scene cannot be reconstructed (SfM, the
    ground plane or the virtual camera failed): the paper's single-image path takes over."""
    try:
        return reconstruct_scene(images_dir, recon_dir, ingest_cfg, sfm_cfg,
                                 beside_mapping=beside_mapping)
    except ReconstructionError as exc:
        what = "SfM" if isinstance(exc, SfMFailure) else type(exc).__name__
        notes.append(f"{what} failed ({exc}); retrieval from the drone images alone")
        log.warning("%s failed for %s: %s; falling back to one image", what, images_dir, exc)
        return None
    except IngestError as exc:
        raise PipelineError(str(exc)) from exc


# The stamp's entries that change the splats but not the reconstruction.
SPLAT_KEYS = ("splat_iterations", "splat_max_gaussians", "splat_train_size",
              "splat_stop_change", "device")


def _without_splats(stamp: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in stamp.items() if k not in SPLAT_KEYS}


def stamp_of(images_dir: Path, cfg: PipelineConfig, sfm_cfg: SfMConfig,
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
        "splat_train_size": cfg.splat_train_size,
        **({"splat_stop_change": cfg.splat_stop_change} if cfg.splat_stop_change else {}),
        # as JSON reads it back (tuples become lists), so an unchanged stamp compares equal
        # (threads change the speed, not the model)
        "sfm": json.loads(json.dumps({k: v for k, v in asdict(sfm_cfg).items()
                                      if k != "num_threads"})),
        **({} if device == "cpu" else {"device": device}),  # GPU splats differ numerically
    }


def reuse(recon_dir: Path,
          stamp: dict[str, Any]) -> tuple[SceneRecord | None, GaussianModel | None]:
    """The scene record of an earlier run with the same input and reconstruction settings, and
    its splats too when their settings are also the same (a sweep over splat options
    reconstructs once)."""
    from worker.splat.model import GaussianModel

    path = recon_dir / STAMP_NAME
    splats = recon_dir / SPLATS_RELPATH
    try:
        if not path.is_file():
            return None, None
        old = json.loads(path.read_text())
        if _without_splats(old) != _without_splats(stamp):
            return None, None
        record = SceneRecord.load(recon_dir)
        if old != stamp or not splats.is_file():
            return record, None
        return record, GaussianModel.load_ply(splats)
    except (OSError, ValueError, KeyError) as exc:  # a half-written earlier run: redo it
        log.warning("cannot reuse %s (%s); reconstructing again", recon_dir, exc)
        return None, None


def training_image(rgb: np.ndarray, K: np.ndarray,
                   max_side: int) -> tuple[np.ndarray, np.ndarray]:
    """The image downscaled so its longer side is at most ``max_side`` (0: unchanged) and its
    intrinsics to match (pixel centres at +0.5, so the pixel grid scales as a whole)."""
    import cv2

    h, w = rgb.shape[:2]
    if not max_side or max(h, w) <= max_side:
        return rgb, K
    s = max_side / max(h, w)
    nw, nh = max(1, round(w * s)), max(1, round(h * s))
    small = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_AREA)
    return small, np.diag([nw / w, nh / h, 1.0]) @ np.asarray(K, np.float64)


STOP_PROBE_SIZE = 128  # px: the top-down render the early stop compares (a mean over the view)


def view_settled(camera: VirtualCamera, tol: float,
                 changes: list[tuple[int, float]]) -> StopFn:
    """A trainer ``stop``: True once the top-down render of the model (``camera``, the T=0
    virtual camera) moved by less than ``tol`` (mean absolute difference, 0..1 per channel)
    since the previous check. Every change measured is appended to ``changes``."""
    import torch

    viewmat = torch.tensor(camera.to_viewmat(), dtype=torch.float32)
    K = torch.tensor(camera.K(STOP_PROBE_SIZE, STOP_PROBE_SIZE), dtype=torch.float32)
    prev: list[torch.Tensor] = []

    def stop(it: int, model: GaussianModel) -> bool:
        with torch.no_grad():
            img, _, _ = model.render(viewmat, K, STOP_PROBE_SIZE, STOP_PROBE_SIZE, "ortho")
        settled = False
        if prev:
            change = float((img - prev[0]).abs().mean())
            changes.append((it, change))
            settled = change < tol
        prev[:] = [img]
        return settled

    return stop


def train_splats(
    record: SceneRecord, cfg: PipelineConfig, report: Progress, timings: dict[str, float],
    device: str = "cpu",
) -> GaussianModel:
    import torch

    from worker.splat.model import GaussianModel
    from worker.splat.trainer import TrainConfig, TrainView, train

    t0 = time.perf_counter()
    views = []
    for v in record.views:
        image, K = training_image(read_rgb(v.path), v.K, cfg.splat_train_size)
        views.append(TrainView(
            image=image.astype(np.float32) / 255.0,
            viewmat=torch.tensor(v.viewmat, dtype=torch.float32),
            K=torch.tensor(K, dtype=torch.float32),
            width=image.shape[1],
            height=image.shape[0],
        ))
    # splat_max_gaussians: None is the trainer's per-pixel budget, 0 no budget at all.
    budget = cfg.splat_max_gaussians
    tcfg = TrainConfig(max_gaussians=UNBOUNDED_GAUSSIANS if budget == 0 else budget, device=device)
    if cfg.splat_iterations is not None:
        tcfg = replace(tcfg, iterations=cfg.splat_iterations)
    total = tcfg.iterations
    tcfg = replace(tcfg, log_every=max(1, total // 50))
    report("training", 0.0, {"iterations": total})
    init = GaussianModel.from_points(record.xyz, record.rgb)
    steps = [0]

    def progress(it: int, loss: float, n: int) -> None:
        steps[0] = it
        report("training", it / total, {"iteration": it, "loss": float(loss), "gaussians": n})

    changes: list[tuple[int, float]] = []
    stop = (view_settled(record.camera, cfg.splat_stop_change, changes)
            if cfg.splat_stop_change > 0 else None)
    model = train(views, init, tcfg, progress, stop)
    timings["train_steps"] = steps[0]
    if changes:
        log.info("training: top-down change per %d steps %s; %d of %d steps",
                 tcfg.stop_check_every, " ".join(f"{it}:{c:.4f}" for it, c in changes),
                 steps[0], total)
    path = record.job_dir / SPLATS_RELPATH
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save_ply(path)
    timings["train_s"] = time.perf_counter() - t0
    report("training", 1.0, {"gaussians": model.num_gaussians})
    return model
