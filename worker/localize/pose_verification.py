"""Pose verification (paper §III-B.1 b, Fig. 4).

A candidate camera is kept when its x-y offset Δd to the previous virtual camera, measured in the
previous camera's frame, and the angle Δθ between the two viewing directions (z axes) are both
small.
Δd is relative to the previous footprint so one threshold serves scenes of any size.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PoseCheck:
    delta_d: float  # x-y offset in units of the previous footprint's larger side
    delta_theta_deg: float  # angle between viewing directions
    accepted: bool


def camera_center(viewmat: np.ndarray) -> np.ndarray:
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    return -R.T @ t


def verify_pose(
    previous_viewmat: np.ndarray,
    candidate_viewmat: np.ndarray,
    previous_extent: float,
    max_offset: float = 0.75,
    max_angle_deg: float = 10.0,
) -> PoseCheck:
    """Δd and Δθ of a candidate against the previous camera (both world-to-camera 4x4)."""
    prev = np.asarray(previous_viewmat, dtype=np.float64)
    cand = np.asarray(candidate_viewmat, dtype=np.float64)
    if previous_extent <= 0:
        raise ValueError("previous_extent must be positive")
    # Candidate centre in the previous camera's frame: its x-y part is the in-plane offset.
    c = prev[:3, :3] @ camera_center(cand) + prev[:3, 3]
    delta_d = float(np.hypot(c[0], c[1]) / previous_extent)
    z_prev = prev[2, :3]  # viewing direction in world coordinates (third row of R)
    z_cand = cand[2, :3]
    cos = float(np.clip(np.dot(z_prev, z_cand), -1.0, 1.0))
    delta_theta = float(np.degrees(np.arccos(cos)))
    return PoseCheck(delta_d, delta_theta, delta_d <= max_offset and delta_theta <= max_angle_deg)
