"""The virtual satellite camera (paper §III-A.3, Eq. 7) and pose interpolation (Eq. 9).

The camera is orthographic and looks straight down the ground-plane normal (camera z = -n).
Its footprint ``S`` (centre ``t_x, t_y``, extents ``s_w, s_h`` in the scene frame) maximises

    J(S) = [sum_S H - lambda_m sum_S exp(-H)] / sum_S H,      lambda_m = 100,

where H is the histogram of the points projected on the plane, counted on a grid of
``grid_cells x grid_cells`` cells spanning S itself (the render's own grid, so growing S trades
more points per cell against blank cells at the border; on a fixed grid the objective would be
scale-free and collapse onto the densest cell). Box sums come from one summed-area table of a
fine histogram, so every candidate window costs O(grid_cells^2).

Conventions: OpenCV camera axes, ``to_viewmat()`` is world-to-camera and ``K()`` the team's
ortho intrinsics (u = fx * x_cam + cx, fx = width / extent_w pixels per scene unit).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from worker.errors import ReconstructionError

log = logging.getLogger(__name__)


class VirtualCameraError(ReconstructionError, ValueError):
    pass


@dataclass(frozen=True)
class VirtualCamera:
    frame: np.ndarray  # world->scene 4x4 (scene z = ground normal, up)
    center_xy: tuple[float, float]  # t_x, t_y in the scene frame
    yaw: float  # radians; image right = (cos yaw, sin yaw) in the scene plane
    extent_w: float  # s_w, scene units across the image width
    extent_h: float  # s_h
    height: float  # camera z in the scene frame, above every point

    def __post_init__(self) -> None:
        if self.extent_w <= 0 or self.extent_h <= 0:
            raise VirtualCameraError(f"extents must be > 0, got {self.extent_w}, {self.extent_h}")
        f = np.asarray(self.frame, float)
        if f.shape != (4, 4) or not np.allclose(f[:3, :3] @ f[:3, :3].T, np.eye(3), atol=1e-6):
            raise VirtualCameraError("frame must be a rigid 4x4 world->scene transform")

    # -- geometry -------------------------------------------------------------------------
    def axes(self) -> np.ndarray:
        """Rows: camera x, y, z axes expressed in the scene frame."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])

    def scene_from_camera_center(self) -> np.ndarray:
        return np.array([self.center_xy[0], self.center_xy[1], self.height])

    def to_viewmat(self) -> np.ndarray:
        """World-to-camera 4x4 for ``worker.splat.rasterize(..., camera_model="ortho")``."""
        R = self.axes()
        cam_from_scene = np.eye(4)
        cam_from_scene[:3, :3] = R
        cam_from_scene[:3, 3] = -R @ self.scene_from_camera_center()
        return cam_from_scene @ np.asarray(self.frame, float)

    def K(self, width: int, height: int) -> np.ndarray:
        return np.array(
            [
                [width / self.extent_w, 0.0, width / 2],
                [0.0, height / self.extent_h, height / 2],
                [0.0, 0.0, 1.0],
            ]
        )

    def pixel_to_plane(self, uv: np.ndarray, width: int, height: int) -> np.ndarray:
        """Scene-plane xy (N, 2) of pixel coordinates (N, 2) (centres at +0.5)."""
        uv = np.atleast_2d(np.asarray(uv, float))
        K = self.K(width, height)
        xc = (uv[:, 0] - K[0, 2]) / K[0, 0]
        yc = (uv[:, 1] - K[1, 2]) / K[1, 1]
        ax = self.axes()
        return np.asarray(self.center_xy) + xc[:, None] * ax[0, :2] + yc[:, None] * ax[1, :2]

    def pixel_to_plane_affine(self, width: int, height: int) -> np.ndarray:
        """[2, 3] affine A with plane xy = A @ (u, v, 1): ``pixel_to_plane`` as a matrix."""
        o, du, dv = self.pixel_to_plane(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]),
                                        width, height)
        return np.c_[du - o, dv - o, o]

    def plane_to_pixel(self, xy: np.ndarray, width: int, height: int) -> np.ndarray:
        xy = np.atleast_2d(np.asarray(xy, float)) - np.asarray(self.center_xy)
        K = self.K(width, height)
        ax = self.axes()
        return np.stack(
            [K[0, 0] * (xy @ ax[0, :2]) + K[0, 2], K[1, 1] * (xy @ ax[1, :2]) + K[1, 2]], axis=1
        )

    def world_to_plane(self, points: np.ndarray) -> np.ndarray:
        """Scene-frame xyz of world points (N, 3)."""
        f = np.asarray(self.frame, float)
        return np.asarray(points, float) @ f[:3, :3].T + f[:3, 3]

    def footprint(self) -> np.ndarray:
        """The 4 scene-plane corners of S (TL, TR, BR, BL in image order)."""
        big = 1000
        uv = np.array([[0, 0], [big, 0], [big, big], [0, big]], float)
        return self.pixel_to_plane(uv, big, big)

    def contains(self, xy: np.ndarray) -> np.ndarray:
        q = self.plane_to_pixel(xy, 1, 1)
        return np.all((q >= 0) & (q <= 1), axis=1)

    # -- Eq. 9 ------------------------------------------------------------------------------
    def interpolate(self, other: VirtualCamera, a: float) -> VirtualCamera:
        """SE(3) interpolation towards ``other`` (same frame), extents interpolated alike;
        the result is projected back onto nadir cameras (it is one already when both are)."""
        if not np.allclose(self.frame, other.frame, atol=1e-9):
            raise VirtualCameraError("interpolation needs both cameras in the same scene frame")
        T = interpolate_pose(self.to_viewmat(), other.to_viewmat(), a)
        return VirtualCamera.from_viewmat(
            self.frame,
            T,
            (1 - a) * self.extent_w + a * other.extent_w,
            (1 - a) * self.extent_h + a * other.extent_h,
        )

    @classmethod
    def from_viewmat(
        cls, frame: np.ndarray, viewmat: np.ndarray, extent_w: float, extent_h: float
    ) -> VirtualCamera:
        """Nadir camera closest to a general world-to-camera pose: its centre and the yaw of
        its x axis in the scene plane (tilt is dropped: the satellite view is nadir)."""
        frame = np.asarray(frame, float)
        cam_from_scene = np.asarray(viewmat, float) @ np.linalg.inv(frame)
        R, t = cam_from_scene[:3, :3], cam_from_scene[:3, 3]
        c = -R.T @ t
        x_axis = R[0]
        yaw = float(np.arctan2(x_axis[1], x_axis[0]))
        return cls(frame, (float(c[0]), float(c[1])), yaw, float(extent_w), float(extent_h),
                   float(c[2]))

    # -- serialisation ------------------------------------------------------------------------
    def to_json(self) -> dict:
        return {
            "frame": np.asarray(self.frame, float).tolist(),
            "center_xy": [float(self.center_xy[0]), float(self.center_xy[1])],
            "yaw": float(self.yaw),
            "extent_w": float(self.extent_w),
            "extent_h": float(self.extent_h),
            "height": float(self.height),
        }

    @classmethod
    def from_json(cls, d: dict | str) -> VirtualCamera:
        if isinstance(d, str):
            d = json.loads(d)
        return cls(
            frame=np.asarray(d["frame"], float),
            center_xy=(float(d["center_xy"][0]), float(d["center_xy"][1])),
            yaw=float(d["yaw"]),
            extent_w=float(d["extent_w"]),
            extent_h=float(d["extent_h"]),
            height=float(d["height"]),
        )


def interpolate_pose(T_prev: np.ndarray, T_k: np.ndarray, a: float) -> np.ndarray:
    """Eq. 9 on world-to-camera 4x4s: R = (R_k R_prev^T)^a R_prev,
    t = R ((1 - a) R_prev^T t_prev + a R_k^T t_k)  (i.e. camera centres interpolated linearly)."""
    Rp, tp = T_prev[:3, :3], T_prev[:3, 3]
    Rk, tk = T_k[:3, :3], T_k[:3, 3]
    rel = Rotation.from_matrix(Rk @ Rp.T).as_rotvec()
    R = Rotation.from_rotvec(a * rel).as_matrix() @ Rp
    t = R @ ((1 - a) * Rp.T @ tp + a * Rk.T @ tk)
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = t
    return out


# -- Eq. 7: initialisation ------------------------------------------------------------------


@dataclass(frozen=True)
class VirtualCameraConfig:
    lambda_m: float = 100.0
    # H is counted on grid_cells^2 cells spanning the window S; None: sqrt(N / 16), so a
    # window holding every point would average 16 per cell (sparse SfM points ~ 8 x 8 cells,
    # a trained splat's 10^5 means 64 x 64). On too fine a grid every window is mostly blank.
    grid_cells: int | None = None
    fine_bins: int = 512  # resolution of the summed-area table over the points' range
    n_centers: int = 25  # candidate centres per axis
    n_extents: int = 16  # candidate extents, geometric between the bounds below
    min_extent_rel: float = 0.15  # of the points' robust span (2nd-98th percentile)
    max_extent_rel: float = 1.2
    aspects: tuple[float, ...] = (1.0,)  # s_w / s_h; satellite tiles are square
    yaws_deg: tuple[float, ...] = (0.0,)  # yaw is free: the frame is not north-aligned
    height_margin_rel: float = 0.1  # camera this far (of the span) above the highest point


@dataclass(frozen=True)
class VirtualCameraFit:
    camera: VirtualCamera
    objective: float
    empty_fraction: float  # cells of the window's grid with H = 0
    grid_cells: int
    n_points_inside: int


def _window_cells(sat: np.ndarray, r0, c0, cell_r, cell_c, g: int) -> np.ndarray:
    """Counts on a g x g grid of windows; r0, c0, cell_* are arrays (M,), in fine-bin units.
    Returns (M, g, g)."""
    k = np.arange(g + 1)
    rr = np.rint(r0[:, None] + cell_r[:, None] * k).astype(int)  # (M, g+1)
    cc = np.rint(c0[:, None] + cell_c[:, None] * k).astype(int)
    # The histogram range is wider than any candidate window reaches into the point cloud;
    # clipping makes cells beyond it zero-width, i.e. zero count, which is what they hold.
    n = sat.shape[0] - 1
    rr, cc = np.clip(rr, 0, n), np.clip(cc, 0, n)
    S = sat[rr[:, :, None], cc[:, None, :]]  # (M, g+1, g+1)
    return S[:, 1:, 1:] - S[:, :-1, 1:] - S[:, 1:, :-1] + S[:, :-1, :-1]


def fit_virtual_camera(
    points: np.ndarray,
    frame: np.ndarray,
    cfg: VirtualCameraConfig | None = None,
) -> VirtualCameraFit:
    """Stage function: Eq. 7 over a grid of centres x extents x aspects x yaws."""
    cfg = cfg or VirtualCameraConfig()
    log.info("virtual camera on %d points with %s", len(points), cfg)
    frame = np.asarray(frame, float)
    ps = np.asarray(points, float) @ frame[:3, :3].T + frame[:3, 3]
    if len(ps) < 10:
        raise VirtualCameraError(f"need >= 10 points to place the virtual camera, got {len(ps)}")
    lo, hi = np.percentile(ps[:, :2], 2, axis=0), np.percentile(ps[:, :2], 98, axis=0)
    span = float(np.max(hi - lo))
    if span <= 0:
        raise VirtualCameraError("projected points have no extent")
    height = float(ps[:, 2].max() + cfg.height_margin_rel * span)
    g = cfg.grid_cells or int(np.clip(round(np.sqrt(len(ps) / 16)), 8, 64))
    extents = np.geomspace(cfg.min_extent_rel * span, cfg.max_extent_rel * span, cfg.n_extents)

    best: tuple[float, float, float, float, float, float, float] | None = None
    for yaw_deg in cfg.yaws_deg:
        yaw = np.radians(yaw_deg)
        c, s = np.cos(yaw), np.sin(yaw)
        # Window coordinates: a along image right, b along image *up*; the fine histogram is
        # axis-aligned in (a, b) so windows are boxes.
        ab = np.stack([ps[:, 0] * c + ps[:, 1] * s, -ps[:, 0] * s + ps[:, 1] * c], axis=1)
        mid = np.median(ab, axis=0)
        half = 0.5 * cfg.max_extent_rel * span + 0.5 * span
        a0, b0 = mid - half
        nb = cfg.fine_bins
        binw = 2 * half / nb
        hist, _, _ = np.histogram2d(
            ab[:, 1], ab[:, 0], bins=nb, range=[[b0, b0 + 2 * half], [a0, a0 + 2 * half]]
        )
        sat = np.zeros((nb + 1, nb + 1))
        sat[1:, 1:] = hist.cumsum(0).cumsum(1)
        ctr = np.stack(
            np.meshgrid(
                np.linspace(-0.5, 0.5, cfg.n_centers) * span + mid[0],
                np.linspace(-0.5, 0.5, cfg.n_centers) * span + mid[1],
            ),
            axis=-1,
        ).reshape(-1, 2)
        for ext in extents:
            for asp in cfg.aspects:
                sw, sh = ext * np.sqrt(asp), ext / np.sqrt(asp)
                m = len(ctr)
                cols0 = (ctr[:, 0] - sw / 2 - a0) / binw
                rows0 = (ctr[:, 1] - sh / 2 - b0) / binw
                H = _window_cells(
                    sat, rows0, cols0, np.full(m, sh / g / binw), np.full(m, sw / g / binw), g
                )
                tot = H.sum(axis=(1, 2))
                pen = np.exp(-H).sum(axis=(1, 2))
                J = np.where(tot > 0, (tot - cfg.lambda_m * pen) / np.maximum(tot, 1), -np.inf)
                i = int(np.argmax(J))
                if best is None or J[i] > best[0]:
                    empty = float(np.mean(H[i] == 0))
                    best = (float(J[i]), yaw, ctr[i, 0], ctr[i, 1], sw, sh, empty)
    assert best is not None
    J, yaw, a_c, b_c, sw, sh, empty = best
    c, s = np.cos(yaw), np.sin(yaw)
    center = (a_c * c - b_c * s, a_c * s + b_c * c)  # back from (a, b) to scene xy
    cam = VirtualCamera(frame, (float(center[0]), float(center[1])), float(yaw), float(sw),
                        float(sh), height)
    n_in = int(cam.contains(ps[:, :2]).sum())
    log.info(
        "virtual camera: centre %s, extent %.4g x %.4g, J=%.4f, empty %.3f of %d^2, %d inside",
        np.round(center, 4), sw, sh, J, empty, g, n_in,
    )
    return VirtualCameraFit(cam, J, empty, g, n_in)
