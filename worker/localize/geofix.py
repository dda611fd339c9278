"""Metric geo-location of the scene centre (our addition to the paper, which only ranks tiles).

The scene centre is the point the drone views converge on (least squares over their optical axes),
dropped onto the ground plane. It maps into the top tile through two known transforms: the final
orthographic camera takes it to a render pixel, and the render↔tile similarity fitted by matching
verification takes that pixel to a tile pixel, which the tile's geo-reference turns into lat/lon.
Where several tiles' alignments agree on the scene's ground position (a grid-cut map, the scene
across tile borders), each gives a fix and :func:`combine` weighs them by their inliers.

Uncertainty (1-σ-like radius in metres) adds the RANSAC residual of the alignment and the spread of
the view convergence, both converted to metres at the tile's ground resolution. Without a verified
alignment the tile centre is all we know, so the radius is half the tile diagonal.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from worker.geo import latlon_to_offset, offset_to_latlon, tile_pixel_to_latlon
from worker.result import GeoFix


@dataclass(frozen=True)
class TileGeoRef:
    lat: float  # tile centre, WGS84 degrees
    lon: float
    extent_m: float  # side of the tile on the ground
    rotation_deg: float = 0.0  # counter-clockwise from north-up (worker.geo)

    @classmethod
    def from_row(cls, lat: float | None, lon: float | None, extent_m: float | None,
                 rotation: float | None) -> TileGeoRef | None:
        """A gallery row's geo-reference; None where the row has none (no lat, lon or extent:
        retrieval-only benchmarks). No rotation means north-up."""
        if lat is None or lon is None or not extent_m:
            return None
        return cls(lat, lon, extent_m, rotation or 0.0)


def convergence_point(centers: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, float]:
    """The point closest to a bundle of rays, and the RMS distance of the rays from it.

    Args:
        centers: [N, 3] camera centres.
        directions: [N, 3] viewing directions (need not be unit).
    """
    c = np.asarray(centers, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    if len(c) < 2:
        raise ValueError("need at least two views to find where they converge")
    # Σ (I - d dᵀ) x = Σ (I - d dᵀ) c
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    A = P.sum(axis=0)
    b = np.einsum("nij,nj->i", P, c)
    if np.linalg.cond(A) > 1e8:
        raise ValueError("views are parallel: no convergence point")
    x = np.linalg.solve(A, b)
    residual = np.einsum("nij,nj->ni", P, x[None] - c)
    return x, float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))


def locate(
    render_pixel: tuple[float, float],
    similarity: np.ndarray | None,
    tile: TileGeoRef,
    tile_size: tuple[int, int],
    alignment_rms_px: float = 0.0,
    centre_spread_px: float = 0.0,
) -> GeoFix:
    """Geo-locate a render pixel through the render→tile similarity into the tile's geo-reference.

    Args:
        render_pixel: (u, v) of the scene centre in the final render.
        similarity: [2, 3] render pixels → tile pixels (at ``tile_size``), or None if unverified.
        tile: geo-reference of the top-ranked tile.
        tile_size: (width, height) of the tile image the similarity refers to.
        alignment_rms_px: RANSAC inlier residual, in tile pixels.
        centre_spread_px: uncertainty of the scene centre itself, in render pixels.
    """
    w, h = tile_size
    m_per_px = tile.extent_m / max(w, h)
    if similarity is None:
        lat, lon = tile_pixel_to_latlon(
            w / 2, h / 2, w, h, tile.lat, tile.lon, tile.extent_m, tile.rotation_deg
        )
        return GeoFix(lat, lon, tile.extent_m * math.sqrt(2) / 2)
    S = np.asarray(similarity, dtype=np.float64)
    u, v = S[:, :2] @ np.asarray(render_pixel, dtype=np.float64) + S[:, 2]
    scale = float(np.hypot(S[0, 0], S[1, 0]))
    lat, lon = tile_pixel_to_latlon(
        float(u), float(v), w, h, tile.lat, tile.lon, tile.extent_m, tile.rotation_deg
    )
    sigma_px = math.hypot(alignment_rms_px, centre_spread_px * scale)
    return GeoFix(lat, lon, max(sigma_px, 1.0) * m_per_px)


def combine(fixes: Sequence[tuple[GeoFix, float]]) -> GeoFix:
    """One fix from the fixes of agreeing alignments (each with its weight, e.g. its inliers):
    their weighted mean; the uncertainty is the larger of their weighted uncertainty and their
    weighted spread about the mean, so alignments that disagree by metres say so."""
    if not fixes:
        raise ValueError("no fixes to combine")
    lat0, lon0 = fixes[0][0].lat, fixes[0][0].lon
    w = np.array([max(float(wt), 1e-9) for _, wt in fixes])
    w = w / w.sum()
    en = np.array([latlon_to_offset(lat0, lon0, f.lat, f.lon) for f, _ in fixes])
    mean = w @ en
    spread = math.sqrt(float(w @ np.sum((en - mean) ** 2, axis=1)))
    sigma = float(w @ np.array([f.uncertainty_m for f, _ in fixes]))
    lat, lon = offset_to_latlon(lat0, lon0, float(mean[0]), float(mean[1]))
    return GeoFix(lat, lon, max(sigma, spread))
