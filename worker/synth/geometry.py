"""Camera and geo-reference helpers for the synthetic data: drone orbits and local lat/lon.

Geo-reference: a local tangent-plane (equirectangular) approximation around a fixed origin,
``lat = lat0 + deg(y / R)``, ``lon = lon0 + deg(x / (R cos lat0))`` with R = 6378137 m (WGS84
equatorial radius); over a town-sized area (~1 km) its error is far below a metre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EARTH_RADIUS_M = 6378137.0
ORIGIN_LATLON = (30.5928, 114.3055)  # arbitrary fixed origin of every synthetic town


def xy_to_latlon(
    x: float, y: float, origin: tuple[float, float] = ORIGIN_LATLON
) -> tuple[float, float]:
    lat0, lon0 = origin
    lat = lat0 + np.degrees(y / EARTH_RADIUS_M)
    lon = lon0 + np.degrees(x / (EARTH_RADIUS_M * np.cos(np.radians(lat0))))
    return float(lat), float(lon)


def latlon_to_xy(
    lat: float, lon: float, origin: tuple[float, float] = ORIGIN_LATLON
) -> tuple[float, float]:
    lat0, lon0 = origin
    y = np.radians(lat - lat0) * EARTH_RADIUS_M
    x = np.radians(lon - lon0) * EARTH_RADIUS_M * np.cos(np.radians(lat0))
    return float(x), float(y)


def look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World-to-camera 4x4 (OpenCV axes) of a camera at ``center`` looking at ``target``, with
    image x parallel to the ground (no roll)."""
    fwd = np.asarray(target, float) - np.asarray(center, float)
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ center
    return T


def pinhole_K(width: int, height: int, hfov_deg: float) -> np.ndarray:
    fx = (width / 2) / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[fx, 0, width / 2], [0, fx, height / 2], [0, 0, 1]], float)


@dataclass(frozen=True)
class OrbitConfig:
    """University-1652-like flight: a descending spiral around the target, always looking at it.

    Altitudes are metres above the ground; the horizontal radius keeps a constant depression
    angle (``pitch_deg`` below the horizon) towards the target."""

    n_views: int = 54
    alt_start_m: float = 256.0  # first view's altitude
    alt_end_m: float = 121.0  # last view's altitude
    pitch_deg: float = 48.0
    turns: float = 1.0  # full circles around the target over the flight
    hfov_deg: float = 55.0  # horizontal field of view of the camera
    start_azimuth_deg: float = 0.0


def orbit_viewmats(target_xyz: np.ndarray, cfg: OrbitConfig) -> list[np.ndarray]:
    n = cfg.n_views
    out = []
    for k in range(n):
        f = k / max(1, n - 1)
        alt = cfg.alt_start_m + (cfg.alt_end_m - cfg.alt_start_m) * f
        radius = alt / np.tan(np.radians(cfg.pitch_deg))
        az = np.radians(cfg.start_azimuth_deg) + 2 * np.pi * cfg.turns * k / n
        c = np.asarray(target_xyz, float) + np.array(
            [radius * np.sin(az), radius * np.cos(az), alt]
        )
        out.append(look_at(c, target_xyz))
    return out
