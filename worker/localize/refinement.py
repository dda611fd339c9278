"""The iterative refinement loop (paper §III-B, Eq. 9–11) over abstract scene, extractor, gallery.

Per iteration t = 1..T:
  1. retrieve the top-K tiles for e_{t-1};
  2. matching verification of the current render against each (≥ N_m RANSAC inliers);
  3. the candidate camera that would see each verified tile (``candidate_camera``) and pose
     verification against the previous camera (Δd, Δθ);
  4. SE(3) interpolation towards each surviving candidate with weight a (Eq. 9);
  5. render at each interpolated pose, extract e_{t,k}, fuse (Eq. 11); the best α·β pose seeds t+1.
If no candidate survives, the previous camera and feature are kept.

The loop only needs three small interfaces, so tests and benchmarks can drive it with any scene
that renders (a trained splat model, or an ideal synthetic top-down renderer).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from worker.localize.candidate_camera import camera_from_alignment
from worker.localize.consistency_fusion import FusionMode, fuse
from worker.localize.geofix import TileGeoRef
from worker.localize.ground_consensus import GroundPlacement, place, support
from worker.localize.matching_verification import (
    LocalFeatures,
    MatchingConfig,
    MatchResult,
    TileFeatureCache,
    extract_local_features,
    match_features,
    match_views_pooled,
)
from worker.localize.pose_verification import verify_pose
from worker.options import DEFAULTS
from worker.render_types import LazyRender, Render, SceneRenderer
from worker.virtual_camera import VirtualCamera

log = logging.getLogger(__name__)


class Extractor(Protocol):
    def extract(self, images: Sequence[np.ndarray]) -> np.ndarray: ...


@dataclass(frozen=True)
class Hit:
    tile_id: str
    score: float


class TileGallery(Protocol):
    def search(self, vectors: np.ndarray, k: int) -> list[list[Hit]]: ...

    def vectors_of(self, tile_ids: Sequence[str]) -> np.ndarray: ...

    # The tile's local features as verification matches them at ``size`` (made at index time
    # when the gallery holds them for this recipe, else extracted now).
    def tile_features(self, tile_id: str, size: int, config: MatchingConfig) -> LocalFeatures: ...

    # None: the tile has no geo-reference; its alignments then agree with no other tile's.
    def georef(self, tile_id: str) -> TileGeoRef | None: ...


@dataclass(frozen=True)
class RefinementConfig:
    # Defaults: the job defaults, defined once in worker.options (the paper's §IV-B values are
    # its PAPER preset: PipelineConfig.from_options({"preset": "paper"}).refinement()).
    iterations: int = DEFAULTS["iterations"]  # T
    top_k: int = DEFAULTS["top_k"]  # K candidates verified per iteration
    interpolation: float = DEFAULTS["interpolation"]  # a of Eq. 9
    lambda_s: float = DEFAULTS["lambda_s"]  # λ_s of Eq. 11
    fusion: FusionMode = DEFAULTS["fusion"]
    # At most this many survivors (most inliers first) are rendered and fused (Eq. 11); 0: all.
    # The paper verifies K = 10, so it never fuses more; with K = 100 a grid of tiles around
    # the scene can make every fused candidate a render and a global feature.
    fusion_k: int = DEFAULTS["fusion_k"]
    max_offset: float = 0.75  # Δd threshold, in previous footprints
    max_angle_deg: float = 10.0  # Δθ threshold
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    render_size: int = DEFAULTS["render_size"]
    ranking_size: int = DEFAULTS["ranking_size"]  # tiles kept in each reported ranking
    # Our additions (the paper: 1.0 alone, margin 0, no window). SfM has no metric scale, so the
    # Eq. 7 footprint may cover a fraction of a tile: T=0 is verified from renders at several
    # multiples of its extent, each tile keeping the one it matches best.
    extent_factors: tuple[float, ...] = DEFAULTS["extent_factors"]
    # > 0: extents matched one at a time until a tile verifies with this x its best rival
    extent_stop: float = DEFAULTS["extent_stop"]
    # A tile verifies when it has >= N_m inliers and, with the tiles whose alignments put the
    # scene at the same ground position, >= margin x the most inliers of any alignment that
    # puts it elsewhere (0: the paper's fixed count alone).
    margin: float = DEFAULTS["margin"]
    # For galleries cut around their target (University-1652, SUES-200), declared by the
    # data-set layout: a verified tile must show the scene centre within this half-width of its
    # middle (fraction of the tile; 0.5 = anywhere inside it). None: not checked.
    centre_window: float | None = None


@dataclass
class IterationState:
    iteration: int
    camera: VirtualCamera
    render: Render
    feature: np.ndarray
    ranking: list[Hit]
    inliers: dict[str, int] = field(default_factory=dict)
    accepted: list[str] = field(default_factory=list)  # tiles whose candidates survived
    # Extra renders to verify against besides (camera, render), e.g. T=0 at wider extents.
    views: list[tuple[VirtualCamera, Render | LazyRender]] = field(default_factory=list)
    # Extra candidate tiles verified besides ranking[:K] (e.g. the drone images' own top-K).
    extra: list[Hit] = field(default_factory=list)
    centre_xy: np.ndarray | None = None  # scene centre on the ground plane (scene frame)
    # Verification of this very state (same renders, candidates): set when a state is carried
    # over unchanged, so the next iteration and the final re-rank need not match it again.
    checks: list[Verification] | None = None

    def all_views(self) -> list[tuple[VirtualCamera, Render | LazyRender]]:
        return [(self.camera, self.render), *self.views]

    def candidates(self, k: int) -> list[Hit]:
        seen, out = set(), []
        for h in [*self.ranking[:k], *self.extra]:
            if h.tile_id not in seen:
                seen.add(h.tile_id)
                out.append(h)
        return out


@dataclass
class Verification:
    tile_id: str
    match: MatchResult
    camera: VirtualCamera | None = None  # candidate camera, when both verifications passed
    reason: str = ""
    view: VirtualCamera | None = None  # the camera of the render that matched best
    view_index: int = 0  # that render's place in the verified state's all_views()
    verified: bool = False  # matching verification passed (count and margin)
    placement: GroundPlacement | None = None  # where the alignment puts the scene
    backing: int = 0  # inliers of the alignments that agree with it, its own included


def wider_views(
    camera: VirtualCamera, renderer: SceneRenderer, factors: Sequence[float]
) -> list[tuple[VirtualCamera, Render | LazyRender]]:
    """Renders of ``camera`` at these multiples of its extent (factor 1, the camera's own render,
    is left out): the ``views`` a T=0 state is verified on besides its own render. Each is
    drawn when first used."""
    cams = [
        replace(camera, extent_w=camera.extent_w * f, extent_h=camera.extent_h * f)
        for f in factors
        if f != 1.0
    ]
    return [(c, LazyRender(renderer, c)) for c in cams]


def verify_candidates(
    state: IterationState,
    gallery: TileGallery,
    cache: TileFeatureCache,
    config: RefinementConfig,
) -> list[Verification]:
    """Matching verification then pose verification of the candidate tiles of ``state``, each
    on the view it matches best; with ``config.extent_stop`` the views are matched extent by
    extent (the state's own first) until a tile verified with that many times its best rival."""
    size = config.render_size
    all_views = state.all_views()
    hits = state.candidates(config.top_k)
    tile_feats = [
        cache.get(f"{hit.tile_id}@{size}",
                  lambda tid=hit.tile_id: gallery.tile_features(tid, size, config.matching))
        for hit in hits
    ]
    if config.matching.pool_views:
        views = [(cam, extract_local_features(r.image, r.mask, config.matching))
                 for cam, r in all_views]
        out = []
        for hit, tf in zip(hits, tile_feats, strict=True):
            pooled = match_views_pooled([(f, c.pixel_to_plane_affine(size, size))
                                         for c, f in views], tf, config.matching)
            out.append(Verification(hit.tile_id, pooled.result, view=views[pooled.view][0],
                                    view_index=pooled.view))
        return _judge(out, state, gallery, config)
    best: list[tuple[MatchResult, int] | None] = [None] * len(hits)
    groups = _extent_groups(state) if config.extent_stop else [list(range(len(all_views)))]
    for g, group in enumerate(groups):
        feats = [(k, extract_local_features(all_views[k][1].image, all_views[k][1].mask,
                                            config.matching)) for k in group]
        for i, tf in enumerate(tile_feats):
            for k, f in feats:
                m = match_features(f, tf, config.matching)
                b = best[i]
                # the most inliers; on a tie the earlier view, as one pass in view order
                if b is None or m.inliers > b[0].inliers or (m.inliers == b[0].inliers
                                                             and k < b[1]):
                    best[i] = (m, k)
        out = [Verification(hit.tile_id, b[0], view=all_views[b[1]][0], view_index=b[1])
               for hit, b in zip(hits, best, strict=True) if b is not None]
        consensus = _consensus(out, state, gallery, config) if g + 1 < len(groups) else None
        if consensus is not None and _clear_winner(out, consensus, config):
            log.info("extent sweep stopped after %d of %d extents", g + 1, len(groups))
            return _judge(out, state, gallery, config, consensus)
    return _judge(out, state, gallery, config)


def _extent_groups(state: IterationState) -> list[list[int]]:
    """The indices into ``state.all_views()`` by extent (a multiple of the state camera's),
    the state camera's own extent first, then in the order the views come."""
    ref = max(state.camera.extent_w, 1e-12)
    groups: dict[float, list[int]] = {}
    for k, (cam, _) in enumerate(state.all_views()):
        groups.setdefault(round(cam.extent_w / ref, 6), []).append(k)
    own = groups.pop(1.0, [])
    return [g for g in [own, *groups.values()] if g]


Consensus = tuple[list[str], list[int], list[int]]  # plausibility, backing, rivals


def _consensus(out: Sequence[Verification], state: IterationState, gallery: TileGallery,
               config: RefinementConfig) -> Consensus:
    """Per verification: why its alignment is implausible ('' if it is not), and, with
    placements set on each, its backing and its best rival (ground_consensus.support)."""
    size = config.render_size
    # The scene-centre window (an option a data-set layout may declare) first; then each tile
    # is weighed against the alignments that put the scene elsewhere on the ground, while those
    # that agree with it (neighbour tiles of a grid sharing the scene) back it.
    plausible = [_centre_check(v, state, config, size) for v in out]
    counts = [v.match.inliers if ok == "" else 0 for v, ok in zip(out, plausible, strict=True)]
    placements = _placements(out, state, gallery, size)
    backing, rivals = support(
        placements, counts, [ok == "" and v.match.accepted(config.matching)
                             for v, ok in zip(out, plausible, strict=True)],
    )
    for i, v in enumerate(out):
        v.placement, v.backing = placements[i], backing[i]
    return plausible, backing, rivals


def _clear_winner(out: Sequence[Verification], consensus: Consensus,
                  config: RefinementConfig) -> bool:
    """Whether a tile passes matching verification with ``extent_stop`` x its best rival."""
    plausible, backing, rivals = consensus
    return any(v.match.accepted(config.matching) and not plausible[i]
               and backing[i] >= config.extent_stop * max(rivals[i], 1)
               for i, v in enumerate(out))


def _judge(out: list[Verification], state: IterationState, gallery: TileGallery,
           config: RefinementConfig, consensus: Consensus | None = None) -> list[Verification]:
    """The verdicts: matching verification (count, centre window, margin) then the pose check
    of each alignment's candidate camera (``consensus``: ``_consensus(out, ...)`` if known)."""
    size = config.render_size
    plausible, backing, rivals = consensus or _consensus(out, state, gallery, config)
    for i, v in enumerate(out):
        if not v.match.accepted(config.matching):
            v.reason = f"{v.match.inliers} inliers < N_m={config.matching.min_inliers}"
            continue
        if plausible[i]:
            v.reason = plausible[i]
            continue
        if backing[i] < config.margin * rivals[i]:
            agreeing = (f" (with the tiles that agree: {backing[i]})"
                        if backing[i] > v.match.inliers else "")
            v.reason = (f"{v.match.inliers} inliers{agreeing} < {config.margin:g} x {rivals[i]} "
                        "(best alignment elsewhere)")
            continue
        assert v.view is not None and v.match.similarity is not None
        try:
            cand = camera_from_alignment(v.view, v.match.similarity, size, size)
        except ValueError as exc:  # RANSAC can return a collapsed similarity on few inliers
            v.reason = f"degenerate alignment: {exc}"
            continue
        v.verified = True
        check = verify_pose(
            v.view.to_viewmat(),
            cand.to_viewmat(),
            previous_extent=max(v.view.extent_w, v.view.extent_h),
            max_offset=config.max_offset,
            max_angle_deg=config.max_angle_deg,
        )
        if check.accepted:
            v.camera = cand
        else:
            v.reason = f"pose check failed: Δd={check.delta_d:.2f}, Δθ={check.delta_theta_deg:.1f}°"
    return out


def _placements(out: Sequence[Verification], state: IterationState, gallery: TileGallery,
                size: int) -> list[GroundPlacement | None]:
    """Where each alignment puts the scene on the ground (None: no alignment or no
    geo-reference), in one frame for the whole gallery."""
    refs = [gallery.georef(v.tile_id) if v.match.similarity is not None else None for v in out]
    origin = next(((r.lat, r.lon) for r in refs if r is not None), None)
    if origin is None:
        return [None] * len(out)
    centre = np.asarray(state.centre_xy if state.centre_xy is not None
                        else state.camera.center_xy, dtype=np.float64)
    # The probe is a scene point, not a pixel offset: views at other extents must agree on it.
    probe = centre + np.array([0.25 * state.camera.extent_w, 0.0])
    placements: list[GroundPlacement | None] = []
    for v, ref in zip(out, refs, strict=True):
        if ref is None or v.view is None or v.match.similarity is None:
            placements.append(None)
            continue
        px = v.view.plane_to_pixel(np.stack([centre, probe]), size, size)
        placements.append(place(v.match.similarity, px[0], px[1], ref, size, origin))
    return placements


def _centre_check(
    v: Verification, state: IterationState, config: RefinementConfig, size: int
) -> str:
    """'' when the tile shows the scene centre within the centre window, else the reason."""
    if v.match.similarity is None or v.view is None:
        return "no alignment"
    if config.centre_window is None or state.centre_xy is None:
        return ""
    px = v.view.plane_to_pixel(np.asarray(state.centre_xy)[None], size, size)[0]
    uv = (v.match.similarity[:, :2] @ px + v.match.similarity[:, 2]) / size
    if np.max(np.abs(uv - 0.5)) > config.centre_window:
        return (
            f"scene centre maps to ({uv[0]:.2f}, {uv[1]:.2f}) of the tile, outside its central "
            f"±{config.centre_window:g}"
        )
    return ""


def refine(
    initial: IterationState,
    renderer: SceneRenderer,
    extractor: Extractor,
    gallery: TileGallery,
    config: RefinementConfig,
    cache: TileFeatureCache | None = None,
    on_iteration: Callable[[IterationState], Any] | None = None,
    companions: Sequence[SceneRenderer] = (),
) -> list[IterationState]:
    """Run T iterations from ``initial`` (the T=0 state); returns all states, T=0 first.

    ``companions``: other renderers of the scene (e.g. the ground mosaic) whose view at each new
    camera is verified beside the render.
    """
    cache = cache or TileFeatureCache()
    states = [initial]
    prev = initial
    for t in range(1, config.iterations + 1):
        if prev.checks is None:  # kept on the state: what its match pictures show
            prev.checks = verify_candidates(prev, gallery, cache, config)
        checks = prev.checks
        inliers = {v.tile_id: v.match.inliers for v in checks}
        survivors = [v for v in checks if v.camera is not None]
        if not survivors:
            log.info("iteration %d: no candidate survived verification; keeping the camera", t)
            state = IterationState(
                t, prev.camera, prev.render, prev.feature, prev.ranking, inliers,
                views=prev.views, extra=prev.extra, centre_xy=prev.centre_xy, checks=checks,
            )
        else:
            fused_from = survivors
            if config.fusion_k and len(survivors) > config.fusion_k:
                fused_from = sorted(survivors, key=lambda v: -v.match.inliers)[:config.fusion_k]
            cams = [
                (v.view or prev.camera).interpolate(v.camera, config.interpolation)
                for v in fused_from
            ]
            renders = [renderer.render(c) for c in cams]
            feats = extractor.extract([r.image for r in renders])
            refs = gallery.vectors_of([v.tile_id for v in fused_from])
            fused = fuse(feats, prev.feature, refs, config.lambda_s, config.fusion)
            ranking = gallery.search(fused.feature[None], config.ranking_size)[0]
            state = IterationState(
                t,
                cams[fused.best],
                renders[fused.best],
                fused.feature,
                ranking,
                inliers,
                [v.tile_id for v in survivors],
                views=[(cams[fused.best], c.render(cams[fused.best])) for c in companions],
                extra=prev.extra,
                centre_xy=prev.centre_xy,
            )
            log.info(
                "iteration %d: %d/%d candidates survived, %d fused, best %s (αβ=%.3f)",
                t,
                len(survivors),
                len(checks),
                len(fused_from),
                fused_from[fused.best].tile_id,
                float(fused.alpha[fused.best] * fused.beta[fused.best]),
            )
        states.append(state)
        if on_iteration is not None:
            on_iteration(state)
        prev = state
    return states
