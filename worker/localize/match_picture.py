"""Match pictures: a render beside a satellite tile with the verified inlier matches drawn.

What a person looks at to see why a candidate was accepted or rejected.
:func:`verification_pictures` draws what verification itself matched (the view that matched
best, splat render or ground mosaic, at its extent, and its very inlier pairs), so the count on
the picture is the one the result records; :func:`match_picture` matches a render and a tile
anew (arrays in, arrays out), for benches and tools.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from worker.images import write_image
from worker.localize.matching_verification import (
    InlierPairs,
    MatchingConfig,
    extract_local_features,
    fit_similarity,
)
from worker.localize.refinement import IterationState
from worker.result import IterationRecord

GAP_PX = 8
HEADER_PX = 28
_INLIER = (40, 230, 80)  # RGB
_OUTLIER = (230, 60, 40)


def _as_rgb_u8(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected an RGB or gray image, got shape {img.shape}")
    return np.ascontiguousarray(img)


def draw_match_picture(
    render: np.ndarray,
    tile: np.ndarray,
    pairs: InlierPairs,
    title: str = "",
    accepted: bool | None = None,
    max_lines: int = 120,
) -> np.ndarray:
    """``render | tile`` side by side (tile scaled to the render's height) under a title bar,
    one line per inlier pair (at most ``max_lines``, evenly chosen). RGB uint8."""
    r, t = _as_rgb_u8(render), _as_rgb_u8(tile)
    h = r.shape[0]
    s = h / t.shape[0]
    t = cv2.resize(t, (max(1, round(t.shape[1] * s)), h), interpolation=cv2.INTER_AREA)
    width = r.shape[1] + GAP_PX + t.shape[1]
    canvas = np.full((HEADER_PX + h, width, 3), 255, np.uint8)
    canvas[HEADER_PX:, : r.shape[1]] = r
    x0 = r.shape[1] + GAP_PX
    canvas[HEADER_PX:, x0:] = t
    colour = _INLIER if accepted is not False else _OUTLIER
    n = pairs.inliers
    pick = np.unique(np.linspace(0, n - 1, min(n, max_lines)).round().astype(int)) if n else []
    for i in pick:
        (u0, v0), (u1, v1) = pairs.render_pts[i], pairs.tile_pts[i] * s
        p0 = (round(float(u0)), round(float(v0)) + HEADER_PX)
        p1 = (round(float(u1)) + x0, round(float(v1)) + HEADER_PX)
        cv2.line(canvas, p0, p1, colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, p0, 2, colour, -1, cv2.LINE_AA)
        cv2.circle(canvas, p1, 2, colour, -1, cv2.LINE_AA)
    text = title or f"{n} inliers of {pairs.matches} matches"
    cv2.putText(canvas, text[:90], (6, HEADER_PX - 9), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (20, 20, 20), 1, cv2.LINE_AA)
    return canvas


def match_picture(
    render: np.ndarray,
    tile: np.ndarray,
    mask: np.ndarray | None = None,
    config: MatchingConfig | None = None,
    label: str = "",
) -> tuple[np.ndarray, InlierPairs]:
    """Stage function: match ``render`` (optionally masked to its covered pixels) against
    ``tile`` (resized to the render's size, as verification does) and draw the picture.

    Returns the RGB picture and the inlier pairs it shows."""
    config = config or MatchingConfig()
    r = _as_rgb_u8(render)
    t = _as_rgb_u8(tile)
    if t.shape[:2] != r.shape[:2]:
        t = cv2.resize(t, (r.shape[1], r.shape[0]), interpolation=cv2.INTER_AREA)
    pairs = fit_similarity(
        extract_local_features(r, mask, config),
        extract_local_features(t, None, config, tile=True),
        config,
    )
    accepted = pairs.inliers >= config.min_inliers and pairs.similarity is not None
    verdict = "verified" if accepted else f"< N_m={config.min_inliers}"
    title = f"{label}  {pairs.inliers} inliers / {pairs.matches} matches ({verdict})".strip()
    return draw_match_picture(r, t, pairs, title, accepted), pairs


PICTURES_PER_ITERATION = 3  # the top tiles of each iteration's ranking (and what decided)


def verification_pictures(
    state: IterationState,
    record: IterationRecord,
    tile_image: Callable[[str], np.ndarray],
    work_dir: Path,
    config: MatchingConfig,
    per_iteration: int = PICTURES_PER_ITERATION,
) -> IterationRecord:
    """The record of ``state`` with a picture of each of its shown tiles' verification: the
    very match the verification made (its view, splat render or ground mosaic, at its extent,
    and its inlier pairs), written to ``matches/match-T<t>-<n>.png`` under ``work_dir``, and
    what the picture shows in ``match_views``. Shown: the top ``per_iteration`` tiles of the
    record's ranking and the verification's most-inlier tile. A state never verified (the
    ``render`` mode) gets none."""
    if not state.checks:
        return record
    by_tile = {v.tile_id: v for v in state.checks}
    shown = [t.tile_id for t in record.ranking[:per_iteration] if t.tile_id in by_tile]
    best = max(state.checks, key=lambda v: v.match.inliers)
    if best.tile_id not in shown:
        shown.append(best.tile_id)
    views = state.all_views()
    (Path(work_dir) / "matches").mkdir(parents=True, exist_ok=True)
    pictures, described = {}, {}
    for n, tile_id in enumerate(shown, start=1):
        v = by_tile[tile_id]
        cam, render = views[v.view_index]
        factor = cam.extent_w / state.camera.extent_w
        verdict = ("accepted" if v.camera is not None else "verified" if v.verified
                   else (v.reason or f"< N_m={config.min_inliers}"))
        described[tile_id] = {
            "inliers": v.match.inliers, "matches": v.match.matches, "view": render.source,
            "extent_factor": round(factor, 3), "verified": v.verified,
            "accepted": v.camera is not None, "verdict": verdict,
        }
        pairs = v.match.pairs or InlierPairs(np.zeros((0, 2)), np.zeros((0, 2)),
                                             v.match.matches, v.match.similarity)
        title = (f"T{state.iteration} {tile_id}  {v.match.inliers} inliers / "
                 f"{v.match.matches} matches, {render.source} x{factor:g} ({verdict})")
        picture = draw_match_picture(render.image, tile_image(tile_id), pairs, title,
                                     v.verified)
        rel = f"matches/match-T{state.iteration}-{n}.png"
        if not write_image(Path(work_dir) / rel, picture[..., ::-1]):
            raise OSError(f"cannot write {Path(work_dir) / rel}")
        pictures[tile_id] = rel
    return replace(record, match_pictures=pictures, match_views=described)
