"""Match pictures: a render beside a satellite tile with the verified inlier matches drawn.

What a person looks at to see why a candidate was accepted or rejected. The keypoints and
descriptors are those of matching verification
(:func:`~worker.localize.matching_verification.extract_local_features`); the matching is
verification's own step (:func:`~worker.localize.matching_verification.fit_similarity`), re-run
here to get the inlier pairs themselves, so the count drawn can differ by a few from the one the
pipeline recorded: RANSAC is randomised.
:func:`match_picture` is pure (arrays in, arrays out); :func:`add_match_pictures` writes them
for a finished result into its work dir.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from worker.localize.matching_verification import (
    InlierPairs,
    MatchingConfig,
    extract_local_features,
    fit_similarity,
)
from worker.result import LocalizationResult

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


def add_match_pictures(
    result: LocalizationResult,
    work_dir: Path,
    tile_images: Mapping[str, Path],
    config: MatchingConfig,
    per_iteration: int = 3,
) -> LocalizationResult:
    """Write ``matches/match-T<t>-<rank>.png`` under ``work_dir`` for the top ``per_iteration``
    tiles of every iteration that has a render, and return the result with each iteration's
    ``match_pictures`` (tile id -> path relative to ``work_dir``). Tiles without an image in
    ``tile_images`` are left out."""
    work_dir = Path(work_dir)
    (work_dir / "matches").mkdir(parents=True, exist_ok=True)
    iterations = []
    for it in result.iterations:
        bgr = cv2.imread(str(work_dir / it.render_path)) if it.render_path else None
        pictures: dict[str, str] = {}
        for rank, tile in enumerate(it.ranking[:per_iteration], start=1):
            path = tile_images.get(tile.tile_id)
            tile_bgr = cv2.imread(str(path)) if bgr is not None and path is not None else None
            if bgr is None or tile_bgr is None:
                continue
            render = bgr[..., ::-1]
            # The stored PNG has no alpha: what the splats did not cover is black.
            picture, _ = match_picture(render, tile_bgr[..., ::-1], render.max(axis=2) > 0,
                                       config, f"T{it.iteration} #{rank} {tile.tile_id}")
            rel = f"matches/match-T{it.iteration}-{rank}.png"
            if not cv2.imwrite(str(work_dir / rel), picture[..., ::-1]):
                raise OSError(f"cannot write {work_dir / rel}")
            pictures[tile.tile_id] = rel
        iterations.append(replace(it, match_pictures=pictures))
    return replace(result, iterations=iterations)
