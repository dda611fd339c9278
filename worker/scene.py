"""The scene record of one job: everything reconstructed from the drone images, on disk.

Layout under the job directory (paths relative to it)::

    images/                       working copies written by ingest
    sfm/model/                    COLMAP model (cameras/images/points3D .bin), sfm/database.db
    scene/points.npz              sparse points: xyz (N, 3), rgb (N, 3) in 0..1
    scene/views.json              registered views: name, image path, viewmat, K, width, height
    scene/plane.json              ground plane (worker.ground_plane.GroundPlane)
    scene/virtual_camera.json     T_0 (worker.virtual_camera.VirtualCamera) and its Eq. 7 fit
    scene/scene.json              manifest: SfM summary, the paths above, splat/render slots
    splats/point_cloud.ply        SPLATS_RELPATH: trained Gaussians (written by the trainer)
    renders/T0.png                RENDER_T0_RELPATH: render from T_0 (written by the pipeline)

The last two are slots only: this module records them when present and never fabricates them.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from worker.ground_plane import GroundPlane, PlaneConfig, fit_ground_plane
from worker.ingest import IngestConfig, IngestResult, ingest_images
from worker.sfm import SfMConfig, run_sfm
from worker.sfm_model import CameraView, export_points, export_views
from worker.virtual_camera import VirtualCamera, VirtualCameraConfig, fit_virtual_camera

log = logging.getLogger(__name__)

SCENE_FORMAT = "geoloc-scene-v1"
SPLATS_RELPATH = "splats/point_cloud.ply"
RENDER_T0_RELPATH = "renders/T0.png"


@dataclass
class SceneRecord:
    job_dir: Path
    sfm: dict  # SfMResult.summary()
    xyz: np.ndarray
    rgb: np.ndarray
    views: list[CameraView]
    plane: GroundPlane
    camera: VirtualCamera  # T_0
    camera_fit: dict = field(default_factory=dict)  # objective, empty_fraction, grid_cells
    ingest: dict = field(default_factory=dict)  # counts and skipped files

    @property
    def model_dir(self) -> Path:
        return self.job_dir / "sfm" / "model"

    @property
    def splats_path(self) -> Path | None:
        p = self.job_dir / SPLATS_RELPATH
        return p if p.is_file() else None

    @property
    def render_t0_path(self) -> Path | None:
        p = self.job_dir / RENDER_T0_RELPATH
        return p if p.is_file() else None

    def save(self) -> Path:
        d = self.job_dir / "scene"
        d.mkdir(parents=True, exist_ok=True)
        np.savez(d / "points.npz", xyz=self.xyz, rgb=self.rgb)
        views = [
            {
                "name": v.name,
                "path": _rel(v.path, self.job_dir),
                "viewmat": v.viewmat.tolist(),
                "K": v.K.tolist(),
                "width": v.width,
                "height": v.height,
            }
            for v in self.views
        ]
        (d / "views.json").write_text(json.dumps(views, indent=1))
        (d / "plane.json").write_text(json.dumps(self.plane.to_json(), indent=1))
        (d / "virtual_camera.json").write_text(
            json.dumps({"camera": self.camera.to_json(), "fit": self.camera_fit}, indent=1)
        )
        manifest = {
            "format": SCENE_FORMAT,
            "sfm": self.sfm,
            "ingest": self.ingest,
            "model_dir": "sfm/model",
            "splats": SPLATS_RELPATH if self.splats_path else None,
            "render_t0": RENDER_T0_RELPATH if self.render_t0_path else None,
        }
        path = d / "scene.json"
        path.write_text(json.dumps(manifest, indent=1))
        return path

    @classmethod
    def load(cls, job_dir: Path) -> SceneRecord:
        job_dir = Path(job_dir)
        d = job_dir / "scene"
        if not (d / "scene.json").is_file():
            raise FileNotFoundError(f"no scene record in {job_dir} (missing scene/scene.json)")
        manifest = json.loads((d / "scene.json").read_text())
        if manifest.get("format") != SCENE_FORMAT:
            raise ValueError(f"unknown scene format {manifest.get('format')!r} in {job_dir}")
        pts = np.load(d / "points.npz")
        views = [
            CameraView(
                name=v["name"],
                path=job_dir / v["path"],
                viewmat=np.asarray(v["viewmat"], float),
                K=np.asarray(v["K"], float),
                width=int(v["width"]),
                height=int(v["height"]),
            )
            for v in json.loads((d / "views.json").read_text())
        ]
        vc = json.loads((d / "virtual_camera.json").read_text())
        return cls(
            job_dir=job_dir,
            sfm=manifest["sfm"],
            xyz=pts["xyz"],
            rgb=pts["rgb"],
            views=views,
            plane=GroundPlane.from_json(json.loads((d / "plane.json").read_text())),
            camera=VirtualCamera.from_json(vc["camera"]),
            camera_fit=vc["fit"],
            ingest=manifest.get("ingest", {}),
        )


def _rel(p: Path, root: Path) -> str:
    try:
        return Path(p).resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return str(p)


def reconstruct_scene(
    source: Path,
    job_dir: Path,
    ingest_cfg: IngestConfig | None = None,
    sfm_cfg: SfMConfig | None = None,
    plane_cfg: PlaneConfig | None = None,
    camera_cfg: VirtualCameraConfig | None = None,
    beside_mapping: Callable[[list[Path]], object] | None = None,
) -> SceneRecord:
    """Stage chain ingest -> SfM -> ground plane -> T_0, saved under ``job_dir``.

    ``beside_mapping(images)`` is told the working images when SfM's mapping starts (work
    that needs only the images can run beside it: extraction and matching keep both cores
    busy, mapping mostly one; not called where SfM fails before it). Raises
    :class:`worker.ingest.IngestError` or :class:`worker.sfm.SfMFailure` (the caller's cue for
    the single-image fallback)."""
    job_dir = Path(job_dir)
    log.info("reconstruct %s into %s", source, job_dir)
    ing: IngestResult = ingest_images(source, job_dir, ingest_cfg)
    sfm_cfg = sfm_cfg or SfMConfig()
    if not ing.uniform_size and sfm_cfg.single_camera:
        log.warning("images differ in size: one camera per image instead of a shared one")
        sfm_cfg = replace(sfm_cfg, single_camera=False)
    images = list(ing.images)
    res = run_sfm(ing.image_dir, job_dir / "sfm", sfm_cfg, [p.name for p in images],
                  on_mapping=None if beside_mapping is None else lambda: beside_mapping(images))
    xyz, rgb = export_points(res.reconstruction)
    views = export_views(res.reconstruction, ing.image_dir)
    centers = np.array([v.center for v in views])
    # Drone photos are upright: the mean image-up direction (-y of each camera) is a coarse up.
    up_hint = -np.mean([v.viewmat[1, :3] for v in views], axis=0)
    plane = fit_ground_plane(xyz, centers, plane_cfg, up_hint=up_hint)
    # Scene x follows the first view's image x projected on the plane: a stable, visible choice.
    fit = fit_virtual_camera(xyz, plane.frame(x_hint=views[0].viewmat[0, :3]), camera_cfg)
    rec = SceneRecord(
        job_dir=job_dir,
        sfm=res.summary(),
        xyz=xyz,
        rgb=rgb,
        views=views,
        plane=plane,
        camera=fit.camera,
        camera_fit={
            "objective": fit.objective,
            "empty_fraction": fit.empty_fraction,
            "grid_cells": fit.grid_cells,
            "n_points_inside": fit.n_points_inside,
        },
        ingest={"n_valid": ing.n_valid, "n_used": len(ing.images), "skipped": ing.skipped},
    )
    rec.save()
    return rec
