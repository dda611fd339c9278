"""Ground plane of the sparse reconstruction (paper §III-A.3): RANSAC, then least squares.

The plane is ``n . x + d = 0`` with unit ``n`` pointing up, towards the drone cameras. The scene
frame is a rigid world->scene 4x4 whose z axis is ``n`` and whose origin is the projection of
the inliers' centroid onto the plane; the virtual satellite camera lives in this frame. SfM has
an arbitrary scale, so the RANSAC threshold is relative to the extent of the points by default.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from worker.errors import ReconstructionError

log = logging.getLogger(__name__)


class PlaneFitError(ReconstructionError, ValueError):
    pass


@dataclass(frozen=True)
class PlaneConfig:
    threshold: float | None = None  # absolute inlier distance; None: threshold_rel * spread
    threshold_rel: float = 0.01  # of the points' robust spread (95th pct distance to median)
    iterations: int = 1000
    seed: int = 0
    min_inliers: int = 10
    # With an up hint (e.g. the mean image-up vector of upright drone photos), planes tilted
    # more than this from it are rejected: facades and degenerate slabs of a thin point cloud
    # can out-vote the ground when there are few points.
    max_tilt_deg: float = 60.0


@dataclass(frozen=True)
class GroundPlane:
    normal: np.ndarray  # (3,) unit, up
    offset: float  # d in n.x + d = 0
    origin: np.ndarray  # (3,) point on the plane below the inliers' centroid
    threshold: float
    n_inliers: int
    n_points: int

    @property
    def inlier_ratio(self) -> float:
        return self.n_inliers / max(1, self.n_points)

    def signed_distance(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x) @ self.normal + self.offset

    def frame(self, x_hint: np.ndarray | None = None) -> np.ndarray:
        """World->scene 4x4: z = normal, x = ``x_hint`` (default world x) projected onto the
        plane, origin = ``self.origin``."""
        n = self.normal
        hints = [x_hint] if x_hint is not None else []
        for h in [*hints, np.array([1.0, 0, 0]), np.array([0, 1.0, 0])]:
            e1 = np.asarray(h, float) - (np.asarray(h, float) @ n) * n
            if np.linalg.norm(e1) > 1e-6:
                break
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        R = np.stack([e1, e2, n])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = -R @ self.origin
        return T

    def to_json(self) -> dict:
        return {
            "normal": self.normal.tolist(),
            "offset": self.offset,
            "origin": self.origin.tolist(),
            "threshold": self.threshold,
            "n_inliers": self.n_inliers,
            "n_points": self.n_points,
        }

    @classmethod
    def from_json(cls, d: dict) -> GroundPlane:
        return cls(
            normal=np.asarray(d["normal"], float),
            offset=float(d["offset"]),
            origin=np.asarray(d["origin"], float),
            threshold=float(d["threshold"]),
            n_inliers=int(d["n_inliers"]),
            n_points=int(d["n_points"]),
        )


def _lsq_plane(x: np.ndarray) -> tuple[np.ndarray, float]:
    c = x.mean(axis=0)
    _, _, vt = np.linalg.svd(x - c, full_matrices=False)
    n = vt[-1]
    return n, float(-n @ c)


def fit_ground_plane(
    points: np.ndarray,
    camera_centers: np.ndarray | None = None,
    cfg: PlaneConfig | None = None,
    up_hint: np.ndarray | None = None,
) -> GroundPlane:
    """Stage function: dominant plane of ``points`` (N, 3), normal oriented towards the
    cameras (or, without cameras, so most points lie on its positive side). ``up_hint``
    restricts candidates to within ``cfg.max_tilt_deg`` of it."""
    cfg = cfg or PlaneConfig()
    log.info("ground plane on %d points with %s", len(points), cfg)
    x = np.asarray(points, float)
    if x.ndim != 2 or x.shape[1] != 3 or len(x) < max(3, cfg.min_inliers):
        raise PlaneFitError(f"need >= {max(3, cfg.min_inliers)} points (N, 3), got {x.shape}")
    if not np.isfinite(x).all():
        raise PlaneFitError("points contain NaN or inf")
    spread = float(np.percentile(np.linalg.norm(x - np.median(x, axis=0), axis=1), 95))
    thr = cfg.threshold if cfg.threshold is not None else cfg.threshold_rel * spread
    if thr <= 0:
        raise PlaneFitError("points are all identical: no plane")

    hint = None
    if up_hint is not None:
        hint = np.asarray(up_hint, float)
        hint = hint / np.linalg.norm(hint)
    min_cos = np.cos(np.radians(cfg.max_tilt_deg))
    rng = np.random.default_rng(cfg.seed)
    best_count, best = -1, None
    for _ in range(cfg.iterations):
        s = x[rng.choice(len(x), 3, replace=False)]
        n = np.cross(s[1] - s[0], s[2] - s[0])
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n /= norm
        if hint is not None and abs(n @ hint) < min_cos:
            continue
        count = int(np.count_nonzero(np.abs((x - s[0]) @ n) < thr))
        if count > best_count:
            best_count, best = count, (n, float(-n @ s[0]))
    if best is None or best_count < cfg.min_inliers:
        raise PlaneFitError(f"no plane with >= {cfg.min_inliers} inliers (best {best_count})")

    # Least-squares refinement, twice: the refit plane can gather a slightly different set.
    n, d = best
    for _ in range(2):
        inl = np.abs(x @ n + d) < thr
        if inl.sum() < 3:
            break
        n, d = _lsq_plane(x[inl])
    inl = np.abs(x @ n + d) < thr

    if hint is not None:
        side = n @ hint
    elif camera_centers is not None and len(camera_centers):
        side = np.median(np.asarray(camera_centers, float) @ n + d)
    else:
        side = np.median(x @ n + d)  # buildings and trees stand above the ground
    if side < 0:
        n, d = -n, -d
    c = x[inl].mean(axis=0)
    origin = c - (c @ n + d) * n
    plane = GroundPlane(n, d, origin, thr, int(inl.sum()), len(x))
    log.info(
        "ground plane: normal %s, %d/%d inliers (thr %.4g)",
        np.round(n, 4), plane.n_inliers, len(x), thr,
    )
    return plane
