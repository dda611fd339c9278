"""Where verified alignments put the scene on the ground, and which of them agree (ours).

A map cut on a regular grid puts the scene anywhere in its tile, often across two or four tiles.
Each tile that shows part of the scene aligns the render to the *same* ground position, so the
alignments are compared on the ground, in one east/north frame for the whole gallery: two agree
when they carry the scene centre, and a point a quarter of the render away from it, to within
``tol`` of each other (position, heading and scale at once). Agreeing alignments support each
other; a tile is out-voted only by alignments that put the scene somewhere else. The fix then
comes from the agreeing alignments, and the tile reported first is the one that contains it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from worker.geo import latlon_to_offset, tile_pixel_to_latlon
from worker.localize.geofix import TileGeoRef

# Agreement radius as a fraction of the tile side: far above the metre-level error of a
# verified alignment, far below the distance between the places a wrong tile suggests.
AGREEMENT_TOL = 0.08


@dataclass(frozen=True)
class GroundPlacement:
    """A scene placement implied by one render→tile alignment: two scene points on the ground,
    in metres east/north of the gallery frame's origin."""

    centre_en: np.ndarray  # (2,) the scene centre
    probe_en: np.ndarray  # (2,) a point a quarter of the render away (heading and scale)
    tol_m: float

    def agrees(self, other: GroundPlacement) -> bool:
        tol = max(self.tol_m, other.tol_m)
        return bool(
            np.linalg.norm(self.centre_en - other.centre_en) <= tol
            and np.linalg.norm(self.probe_en - other.probe_en) <= tol
        )


def place(
    similarity: np.ndarray,
    centre_px: np.ndarray,
    probe_px: np.ndarray,
    ref: TileGeoRef,
    size: int,
    origin: tuple[float, float],
) -> GroundPlacement:
    """The placement one alignment implies: render pixels → tile pixels (``similarity``, at a
    ``size`` px tile) → lat/lon (the tile's geo-reference) → metres from ``origin`` (lat, lon)."""
    S = np.asarray(similarity, dtype=np.float64)

    def on_ground(px: np.ndarray) -> np.ndarray:
        u, v = S[:, :2] @ px + S[:, 2]
        lat, lon = tile_pixel_to_latlon(float(u), float(v), size, size, ref.lat, ref.lon,
                                        ref.extent_m, ref.rotation_deg)
        return np.array(latlon_to_offset(origin[0], origin[1], lat, lon))

    return GroundPlacement(on_ground(np.asarray(centre_px, float)),
                           on_ground(np.asarray(probe_px, float)), AGREEMENT_TOL * ref.extent_m)


def support(placements: Sequence[GroundPlacement | None], inliers: Sequence[int],
            counted: Sequence[bool]) -> tuple[list[int], list[int]]:
    """Per alignment: the inliers of every ``counted`` alignment that agrees with it (itself
    included), and the most inliers of any alignment that does not (the best rival).

    An alignment without a placement (no similarity, or a tile without a geo-reference) agrees
    only with itself, which is the plain margin over every other candidate.
    """
    n = len(placements)
    agree = np.eye(n, dtype=bool)
    placed = [i for i, p in enumerate(placements) if p is not None]
    ps = [p for p in placements if p is not None]
    if ps:
        centre = np.array([p.centre_en for p in ps])
        probe = np.array([p.probe_en for p in ps])
        tol = np.array([p.tol_m for p in ps])
        tol = np.maximum(tol[:, None], tol[None, :])  # as GroundPlacement.agrees

        def dist(x: np.ndarray) -> np.ndarray:
            return np.linalg.norm(x[:, None] - x[None, :], axis=-1)

        agree[np.ix_(placed, placed)] = (dist(centre) <= tol) & (dist(probe) <= tol)
    inl = np.asarray(inliers, dtype=np.int64)
    own = np.where(np.asarray(counted, bool), inl, 0)
    backing = [int(own[agree[i]].sum() + (0 if counted[i] else inl[i])) for i in range(n)]
    rivals = [int(inl[~agree[i]].max(initial=0)) for i in range(n)]
    return backing, rivals


def containing_tile(
    fix_latlon: tuple[float, float], tiles: Sequence[tuple[str, TileGeoRef]]
) -> str | None:
    """Of ``tiles``, the one that contains the fix nearest its middle (overlapping grids hold
    a point in several tiles); None when none contains it."""
    best: tuple[float, str] | None = None
    for tile_id, ref in tiles:
        east, north = latlon_to_offset(ref.lat, ref.lon, *fix_latlon)
        r = math.radians(ref.rotation_deg)  # into the tile's own axes (worker.geo's sign)
        x = math.cos(r) * east + math.sin(r) * north
        y = -math.sin(r) * east + math.cos(r) * north
        off = max(abs(x), abs(y)) / ref.extent_m
        if off <= 0.5 and (best is None or off < best[0]):
            best = (off, tile_id)
    return None if best is None else best[1]
