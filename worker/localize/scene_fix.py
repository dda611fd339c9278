"""The last step of ``localize_scene``: the scene's metric location from the final state, and
the final ranking with the tile that contains it first (the pieces are ``geofix``'s)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from worker.localize.adapters import GalleryTiles
from worker.localize.geofix import TileGeoRef, combine, convergence_point, locate
from worker.localize.matching_verification import (
    MatchResult,
    extract_local_features,
    match_features,
)
from worker.localize.refinement import Hit, IterationState, Verification
from worker.localize.run_config import PipelineConfig
from worker.result import GeoFix
from worker.scene import SceneRecord
from worker.virtual_camera import VirtualCamera


def scene_centre(record: SceneRecord) -> tuple[np.ndarray, float]:
    """Where the drone views converge (world xyz) and the RMS miss of their axes."""
    centers = np.array([v.center for v in record.views])
    dirs = np.array([v.viewmat[2, :3] for v in record.views])
    try:
        return convergence_point(centers, dirs)
    except ValueError:
        return record.xyz.mean(axis=0), 0.0


def fix_scene(
    record: SceneRecord,
    final: IterationState,
    tiles: GalleryTiles,
    cfg: PipelineConfig,
    checks: Sequence[Verification] = (),
) -> tuple[GeoFix | None, IterationState]:
    """Scene centre (where the drone views converge) → render pixel → tile → lat/lon; and the
    final state with the tile that contains the fix ranked first.

    Verified alignments that agree on the scene's ground position (a scene across tile
    borders) each carry the centre into their tile and are weighed by inliers, whichever tiles
    they are with. Without a verified alignment the top tile is matched afresh against the
    final render (modes that verify nothing), or only its centre is known and the uncertainty
    says so.
    """
    if not final.ranking:
        return None, final
    size = cfg.render_size
    centre, spread = scene_centre(record)
    fixes = [(v, ref, _alignment_fix(v.view, v.match, ref, centre, spread, size))
             for v in _agreeing(checks)
             if v.view is not None and (ref := tiles.georef(v.tile_id)) is not None]
    if fixes:
        fix = combine([(f, v.match.inliers) for v, _, f in fixes])
        # The tile that holds the fix, whether or not it verified itself (the scene may show
        # more of a neighbour); the strongest alignment's tile where the map has none.
        top = tiles.containing(fix.lat, fix.lon) or fixes[0][0].tile_id
        rest = [h for h in final.ranking if h.tile_id != top]
        hit = next((h for h in final.ranking if h.tile_id == top), None)
        if hit is None:
            hit = Hit(top, float(tiles.vectors_of([top])[0] @ final.feature))
        return fix, replace(final, ranking=[hit, *rest][: max(len(final.ranking), 1)])
    top_id = final.ranking[0].tile_id
    ref = tiles.georef(top_id)
    if ref is None:
        return None, final
    match = None
    if not checks:
        mcfg = cfg.refinement().matching
        match = match_features(
            extract_local_features(final.render.image, final.render.mask, mcfg),
            extract_local_features(tiles.tile_image(top_id, size), None, mcfg, tile=True),
            mcfg,
        )
        match = match if match.accepted(mcfg) else None
    return _alignment_fix(final.camera, match, ref, centre, spread, size), final


def _agreeing(checks: Sequence[Verification]) -> list[Verification]:
    """The verified alignments that agree with the best-backed one, strongest first."""
    verified = sorted((v for v in checks if v.verified),
                      key=lambda v: (-v.backing, -v.match.inliers))
    if not verified:
        return []
    best = verified[0]
    return [best] + [
        v for v in verified[1:]
        if best.placement is not None and v.placement is not None
        and v.placement.agrees(best.placement)
    ]


def _alignment_fix(cam: VirtualCamera, match: MatchResult | None, ref: TileGeoRef,
                   centre: np.ndarray, spread: float, size: int) -> GeoFix:
    """The scene centre carried through one render→tile alignment (None: the tile centre)."""
    xy = cam.world_to_plane(centre[None])[0, :2]
    pixel = cam.plane_to_pixel(xy[None], size, size)[0]
    if match is None:
        return locate((float(pixel[0]), float(pixel[1])), None, ref, (size, size))
    return locate((float(pixel[0]), float(pixel[1])), match.similarity, ref, (size, size),
                  match.rms_px, spread * size / cam.extent_w)
