"""What a COLMAP model gives the later stages: its sparse points and its registered views as
the splat trainer needs them; and the similarity that compares a model with ground truth."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class CameraView:
    """One registered image as the splat trainer needs it (OpenCV axes, undistorted PINHOLE)."""

    name: str
    path: Path
    viewmat: np.ndarray  # world-to-camera 4x4
    K: np.ndarray  # 3x3
    width: int
    height: int

    @property
    def center(self) -> np.ndarray:
        R, t = self.viewmat[:3, :3], self.viewmat[:3, 3]
        return -R.T @ t


def export_points(rec: object) -> tuple[np.ndarray, np.ndarray]:
    """Sparse points: xyz (N, 3) float64 and rgb (N, 3) float32 in 0..1."""
    pts = rec.points3D  # type: ignore[attr-defined]
    if not len(pts):
        return np.zeros((0, 3)), np.zeros((0, 3), np.float32)
    xyz = np.array([p.xyz for p in pts.values()], np.float64)
    rgb = np.array([p.color for p in pts.values()], np.float32) / 255.0
    return xyz, rgb


def _K(camera: object) -> np.ndarray:
    if not camera.is_undistorted():  # type: ignore[attr-defined]
        raise ValueError(
            f"camera model {camera.model_name} has distortion; use PINHOLE or undistort first"  # type: ignore[attr-defined]
        )
    return np.asarray(camera.calibration_matrix(), np.float64)  # type: ignore[attr-defined]


def export_views(rec: object, image_dir: Path) -> list[CameraView]:
    """Registered images sorted by name, with world-to-camera 4x4 and PINHOLE K."""
    out = []
    for img in rec.images.values():  # type: ignore[attr-defined]
        if not img.has_pose:
            continue
        T = np.eye(4)
        T[:3, :4] = img.cam_from_world().matrix()
        cam = img.camera
        out.append(CameraView(name=img.name, path=Path(image_dir) / img.name, viewmat=T,
                              K=_K(cam), width=int(cam.width), height=int(cam.height)))
    return sorted(out, key=lambda v: v.name)


def align_similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama: s, R, t minimising ||dst - (s R src + t)||, for (N, 3) point sets (N >= 3).
    Used to compare a reconstruction with ground truth (e.g. camera centres)."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    U, D, Vt = np.linalg.svd(xd.T @ xs / len(src))
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / xs.var(0).sum())
    return s, R, mu_d - s * R @ mu_s
