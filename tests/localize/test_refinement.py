"""The refinement loop on an ideal scene: the synthetic town rendered top-down at any camera.

No SfM or splats: the scene frame is the town's own (x east, y north), so the true tile's camera
is known exactly and the loop's pull towards it can be measured in metres and degrees.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np
import pytest

from worker.localize.final_ranking import rerank_by_inliers
from worker.localize.geofix import TileGeoRef
from worker.localize.matching_verification import (
    LocalFeatures,
    MatchingConfig,
    TileFeatureCache,
    extract_local_features,
)
from worker.localize.refinement import (
    Hit,
    IterationState,
    RefinementConfig,
    Render,
    refine,
    verify_candidates,
    wider_views,
)
from worker.pipeline import PipelineConfig
from worker.virtual_camera import VirtualCamera

SIZE = 256
EXTENT = 240.0
# The paper's §IV-B stage settings (N_m = 50, no margin, plain SIFT matching): the tests below
# that are about the loop's mechanics, not our matcher, pin them.
PAPER_CFG = PipelineConfig.from_options({"preset": "paper"}).refinement()


class IdealRenderer:
    def __init__(self, town) -> None:  # type: ignore[no-untyped-def]
        self.town = town

    def render(self, camera: VirtualCamera) -> Render:
        from worker.synth import DRONE_LIGHTING, render_topdown

        img = render_topdown(
            self.town,
            camera.center_xy,
            camera.extent_w,
            SIZE,
            math.degrees(camera.yaw),
            DRONE_LIGHTING,
        )
        return Render(img, np.ones(img.shape[:2], bool))


class MemoryGallery:
    """Exact inner-product search over tiles held in memory, north-up at known town xy."""

    def __init__(self, ids: list[str], images: list[np.ndarray], extractor,  # type: ignore[no-untyped-def]
                 centres: dict[str, tuple[float, float]] | None = None) -> None:
        self.ids, self.images = ids, dict(zip(ids, images, strict=True))
        self.vectors = extractor.extract(images)
        self.centres = centres or {}

    def georef(self, tile_id: str) -> TileGeoRef | None:
        from worker.synth.geometry import xy_to_latlon

        if tile_id not in self.centres:
            return None
        return TileGeoRef(*xy_to_latlon(*self.centres[tile_id]), EXTENT)

    def search(self, vectors: np.ndarray, k: int) -> list[list[Hit]]:
        scores = np.atleast_2d(vectors) @ self.vectors.T
        return [[Hit(self.ids[i], float(row[i])) for i in np.argsort(-row)[:k]] for row in scores]

    def vectors_of(self, tile_ids: Sequence[str]) -> np.ndarray:
        return self.vectors[[self.ids.index(t) for t in tile_ids]]

    def tile_features(self, tile_id: str, size: int, config: MatchingConfig) -> LocalFeatures:
        assert size == SIZE
        return extract_local_features(self.images[tile_id], None, config, tile=True)


@pytest.fixture(scope="module")
def world():  # type: ignore[no-untyped-def]
    from worker.features import get_extractor
    from worker.synth import SATELLITE_LIGHTING, make_town, render_topdown

    town = make_town(21)
    true_xy = (40.0, -30.0)
    centres = {"true": true_xy, "d1": (-250.0, 200.0), "d2": (260.0, 240.0), "d3": (-230.0, -260.0)}
    ids = list(centres)
    images = [render_topdown(town, centres[t], EXTENT, SIZE, 0.0, SATELLITE_LIGHTING) for t in ids]
    extractor = get_extractor("offline")
    extractor.fit(images)
    return town, true_xy, MemoryGallery(ids, images, extractor, centres), extractor


def _start(town, extractor, gallery, camera: VirtualCamera) -> IterationState:  # type: ignore[no-untyped-def]
    render = IdealRenderer(town).render(camera)
    feat = extractor.extract([render.image])[0]
    return IterationState(0, camera, render, feat, gallery.search(feat[None], 10)[0])


def test_refinement_pulls_a_perturbed_camera_onto_the_true_tile(world) -> None:  # type: ignore[no-untyped-def]
    town, true_xy, gallery, extractor = world
    start = VirtualCamera(
        np.eye(4),
        (true_xy[0] + 35.0, true_xy[1] - 25.0),
        math.radians(70),
        1.15 * EXTENT,
        1.15 * EXTENT,
        100.0,
    )
    cfg = RefinementConfig(iterations=2, render_size=SIZE)
    states = refine(
        _start(town, extractor, gallery, start),
        IdealRenderer(town),
        extractor,
        gallery,
        cfg,
        TileFeatureCache(),
    )
    assert [s.iteration for s in states] == [0, 1, 2]
    assert states[1].accepted and states[1].accepted[0] == "true"
    assert states[1].inliers["true"] >= cfg.matching.min_inliers
    # a = 0.8 per iteration: the residual offset shrinks by ~5x each time.
    errs = [math.dist(s.camera.center_xy, true_xy) for s in states]
    print("centre errors (m):", [round(e, 2) for e in errs], "inliers:", states[1].inliers)
    assert errs[0] > 40 and errs[1] < 0.35 * errs[0] and errs[2] < 3.0, errs
    yaw_err = abs((math.degrees(states[-1].camera.yaw) + 180) % 360 - 180)
    assert yaw_err < 4.0
    assert states[-1].camera.extent_w == pytest.approx(EXTENT, rel=0.03)
    assert states[-1].ranking[0].tile_id == "true"


def test_candidates_below_n_m_are_rejected_and_the_camera_is_kept(world) -> None:  # type: ignore[no-untyped-def]
    town, true_xy, gallery, extractor = world
    # Looking at a patch of town that no tile shows: nothing can verify.
    cam = VirtualCamera(np.eye(4), (-420.0, 20.0), 0.3, EXTENT, EXTENT, 100.0)
    state = _start(town, extractor, gallery, cam)
    cfg = replace(PAPER_CFG, iterations=1, render_size=SIZE)
    checks = verify_candidates(state, gallery, TileFeatureCache(), cfg)
    assert len(checks) == 4 and all(v.camera is None for v in checks)
    assert all("N_m=50" in v.reason for v in checks)
    states = refine(state, IdealRenderer(town), extractor, gallery, cfg)
    assert states[1].camera is cam and states[1].feature is state.feature
    assert states[1].accepted == []


def test_rerank_puts_the_verified_tile_first(world) -> None:  # type: ignore[no-untyped-def]
    town, true_xy, gallery, extractor = world
    cam = VirtualCamera(np.eye(4), (true_xy[0] + 10, true_xy[1]), 0.5, EXTENT, EXTENT, 100.0)
    state = _start(town, extractor, gallery, cam)
    # Pretend the global descriptor ranked the true tile last.
    state.ranking = [h for h in state.ranking if h.tile_id != "true"] + [
        h for h in state.ranking if h.tile_id == "true"
    ]
    ranking, inliers, _ = rerank_by_inliers(
        state, gallery, TileFeatureCache(), RefinementConfig(render_size=SIZE)
    )
    assert ranking[0].tile_id == "true" and inliers["true"] >= 50
    assert [h.tile_id for h in ranking[1:]] == [h.tile_id for h in state.ranking[:-1]]


def test_wider_views_verify_a_tile_the_t0_footprint_only_fills_a_third_of(world) -> None:  # type: ignore[no-untyped-def]
    town, true_xy, gallery, extractor = world
    cam = VirtualCamera(np.eye(4), (true_xy[0] + 8, true_xy[1] - 5), 0.9, EXTENT / 3,
                        EXTENT / 3, 100.0)  # fmt: skip
    state = _start(town, extractor, gallery, cam)
    # every extent matched (no sweep stop): the tile keeps the best of them
    cfg = RefinementConfig(render_size=SIZE, extent_factors=(1.0, 2.0, 3.0), extent_stop=0.0)
    state.views = wider_views(cam, IdealRenderer(town), cfg.extent_factors)
    checks = {v.tile_id: v for v in verify_candidates(state, gallery, TileFeatureCache(), cfg)}
    true = checks["true"]
    assert true.verified and true.camera is not None, true.reason
    # The tile is matched from the render whose footprint is closest to its own...
    assert true.view is not None and true.view.extent_w == pytest.approx(EXTENT, rel=0.01)
    # ...and the candidate camera takes the tile's footprint and centre.
    assert true.camera.extent_w == pytest.approx(EXTENT, rel=0.05)
    assert math.dist(true.camera.center_xy, true_xy) < 3.0
    assert not any(v.verified for t, v in checks.items() if t != "true")


def test_margin_and_centre_window_reject_with_a_reason(world) -> None:  # type: ignore[no-untyped-def]
    town, true_xy, gallery, extractor = world
    cam = VirtualCamera(np.eye(4), (true_xy[0] + 10, true_xy[1]), 0.5, EXTENT, EXTENT, 100.0)
    state = _start(town, extractor, gallery, cam)
    cfg = RefinementConfig(render_size=SIZE, margin=2.0, centre_window=0.3)
    state.centre_xy = np.array(true_xy)  # the tile is cut around it: inside the window
    checks = {v.tile_id: v for v in verify_candidates(state, gallery, TileFeatureCache(), cfg)}
    assert checks["true"].verified, checks["true"].reason
    # A scene centre 100 m east of the tile's middle (0.42 of 240 m) is outside ±0.3.
    state.centre_xy = np.array([true_xy[0] + 100.0, true_xy[1]])
    v = next(c for c in verify_candidates(state, gallery, TileFeatureCache(), cfg)
             if c.tile_id == "true")  # fmt: skip
    assert not v.verified and v.camera is None and "scene centre" in v.reason
    # A margin no tile can reach leaves every candidate unverified and says why.
    state.centre_xy = None
    strict = RefinementConfig(render_size=SIZE, margin=1000.0)
    checks = verify_candidates(state, gallery, TileFeatureCache(), strict)
    assert not any(c.verified for c in checks)
    assert "1000 x" in next(c for c in checks if c.tile_id == "true").reason


def test_a_collapsed_similarity_is_rejected_not_raised(world, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    # RANSAC on a handful of inliers can return a zero-scale similarity; that tile is not
    # verified (with the reason) and the scene goes on — it used to fail the whole scene.
    import worker.localize.refinement as refinement
    from worker.localize.matching_verification import MatchResult

    town, true_xy, gallery, extractor = world
    cam = VirtualCamera(np.eye(4), true_xy, 0.5, EXTENT, EXTENT, 100.0)
    state = _start(town, extractor, gallery, cam)
    collapsed = MatchResult(60, 80, np.zeros((2, 3)), 1.0)
    monkeypatch.setattr(refinement, "match_features", lambda *a, **k: collapsed)
    cfg = RefinementConfig(render_size=SIZE, margin=0.0)  # four equal counts: no margin veto
    checks = verify_candidates(state, gallery, TileFeatureCache(), cfg)
    assert checks and all(not v.verified and "degenerate" in v.reason for v in checks)


class BlurredRenderer(IdealRenderer):
    """What soft CPU splats give: the scene, blurred past what SIFT can match."""

    def render(self, camera: VirtualCamera) -> Render:
        import cv2

        r = super().render(camera)
        return Render(cv2.GaussianBlur(r.image, (0, 0), 5.0), r.mask)


def test_companion_views_verify_what_a_blurred_render_cannot(world) -> None:  # type: ignore[no-untyped-def]
    town, true_xy, gallery, extractor = world
    blurred, sharp = BlurredRenderer(town), IdealRenderer(town)
    cam = VirtualCamera(np.eye(4), (true_xy[0] + 20, true_xy[1] - 10), 0.4, EXTENT, EXTENT, 100.0)
    cfg = replace(PAPER_CFG, iterations=1, render_size=SIZE)
    render = blurred.render(cam)
    feat = extractor.extract([render.image])[0]
    state = IterationState(0, cam, render, feat, gallery.search(feat[None], 10)[0])
    assert not any(v.verified for v in verify_candidates(state, gallery, TileFeatureCache(), cfg))
    state.views = [(cam, sharp.render(cam))]  # e.g. the ground mosaic at the same camera
    states = refine(state, blurred, extractor, gallery, cfg, companions=[sharp])
    assert states[1].accepted == ["true"]
    # The moved camera brings its own companion view, so the final re-rank still verifies.
    assert [c for c, _ in states[1].views] == [states[1].camera]
    ranking, inliers, checks = rerank_by_inliers(states[1], gallery, TileFeatureCache(), cfg)
    assert ranking[0].tile_id == "true" and inliers["true"] >= cfg.matching.min_inliers
    # ...which the blurred render alone would not.
    bare = replace(states[1], views=[], checks=None)
    assert "true" not in [v.tile_id for v in checks if not v.verified]
    assert not any(v.verified for v in verify_candidates(bare, gallery, TileFeatureCache(), cfg))


def _border_scene(world):  # type: ignore[no-untyped-def]
    """Two tiles of a grid-cut map share the scene across their border (and one far tile):
    the gallery, the T=0 state with all three as candidates, and the scene centre."""
    from worker.features import get_extractor
    from worker.synth import SATELLITE_LIGHTING, render_topdown

    town, true_xy, _, _ = world
    west, east = (true_xy[0] - 70.0, true_xy[1]), (true_xy[0] + 170.0, true_xy[1])  # 240 m apart
    centres = {"west": west, "east": east, "far": (-250.0, 200.0)}
    ids = list(centres)
    images = [render_topdown(town, centres[t], EXTENT, SIZE, 0.0, SATELLITE_LIGHTING) for t in ids]
    extractor = get_extractor("offline")
    extractor.fit(images)
    gallery = MemoryGallery(ids, images, extractor, centres)
    scene_xy = (true_xy[0] + 40.0, true_xy[1] + 5.0)  # 10 m west of the border: in "west"
    cam = VirtualCamera(np.eye(4), scene_xy, 0.3, EXTENT, EXTENT, 100.0)
    state = _start(town, extractor, gallery, cam)
    state.extra = [Hit(t, 0.0) for t in ids]
    state.centre_xy = np.array(scene_xy)
    return gallery, state, scene_xy


class CountingRenderer(IdealRenderer):
    calls = 0

    def render(self, camera: VirtualCamera) -> Render:
        self.calls += 1
        return super().render(camera)


def test_fusion_k_renders_only_the_survivors_with_most_inliers(world) -> None:  # type: ignore[no-untyped-def]
    town, _, _, extractor = world
    gallery, state, _ = _border_scene(world)
    cfg = RefinementConfig(iterations=1, render_size=SIZE, margin=1.3,
                           matching=MatchingConfig(min_inliers=8))
    runs = {}
    for k in (0, 1):
        renderer = CountingRenderer(town)
        start = replace(state, checks=None)
        states = refine(start, renderer, extractor, gallery, replace(cfg, fusion_k=k))
        runs[k] = (renderer.calls, states[1], start.checks)
    (all_calls, all_state, _), (one_calls, one_state, checks) = runs[0], runs[1]
    assert sorted(all_state.accepted) == sorted(one_state.accepted) == ["east", "west"]
    assert (all_calls, one_calls) == (2, 1)  # one render per fused candidate
    # The one candidate fused is the survivor with the most inliers: the camera moved onto it.
    best = max((v for v in checks if v.camera is not None), key=lambda v: v.match.inliers)
    want = best.view.interpolate(best.camera, cfg.interpolation)
    np.testing.assert_allclose(one_state.camera.center_xy, want.center_xy)


def test_tiles_that_share_the_scene_back_each_other(world) -> None:  # type: ignore[no-untyped-def]
    # A grid-cut map: the scene straddles the border of two tiles, each showing half of it. Both
    # alignments put the scene at the same ground position, so neither vetoes the other by the
    # margin (the old rule verified the stronger alone), and the tile holding the centre is
    # found from the fix. An alignment that puts the scene elsewhere is still a rival.
    from worker.localize.ground_consensus import containing_tile, support
    from worker.synth.geometry import latlon_to_xy

    gallery, state, scene_xy = _border_scene(world)
    ids = gallery.ids
    cfg = RefinementConfig(render_size=SIZE, margin=1.3, matching=MatchingConfig(min_inliers=8))
    checks = {v.tile_id: v for v in verify_candidates(state, gallery, TileFeatureCache(), cfg)}
    w, e = checks["west"], checks["east"]
    print({t: (v.match.inliers, v.backing, v.reason) for t, v in checks.items()})
    assert w.match.inliers >= 20 and e.match.inliers >= 20
    assert w.verified and e.verified, (w.reason, e.reason)
    assert w.placement is not None and e.placement is not None and w.placement.agrees(e.placement)
    assert w.backing == e.backing == w.match.inliers + e.match.inliers
    # Where the alignments put the scene centre: within a few metres of the truth, in "west".
    for v in (w, e):
        got = latlon_to_xy(*_centre_latlon(v, state, gallery))
        assert math.dist(got, scene_xy) < 3.0, (v.tile_id, got)
    refs = [(t, gallery.georef(t)) for t in ids]
    assert containing_tile(_centre_latlon(e, state, gallery), refs) == "west"
    # The same alignment moved 60 m away disagrees: it becomes the other's rival.
    moved = replace(e.placement, centre_en=e.placement.centre_en + 60.0)
    counts = [w.match.inliers, e.match.inliers]
    assert support([w.placement, moved], counts, [True, True]) == (counts, counts[::-1])
    assert support([w.placement, e.placement], counts, [True, True]) == ([sum(counts)] * 2, [0, 0])
    # Without a geo-reference an alignment agrees with nothing but itself.
    assert support([w.placement, None], counts, [True, True]) == (counts, counts[::-1])


def _centre_latlon(v, state, gallery) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    from worker.geo import tile_pixel_to_latlon

    ref = gallery.georef(v.tile_id)
    px = v.view.plane_to_pixel(state.centre_xy[None], SIZE, SIZE)[0]
    u, w = v.match.similarity[:, :2] @ px + v.match.similarity[:, 2]
    return tile_pixel_to_latlon(float(u), float(w), SIZE, SIZE, ref.lat, ref.lon, ref.extent_m)


def _counting_matches(monkeypatch) -> list[int]:  # type: ignore[no-untyped-def]
    import worker.localize.refinement as refinement

    calls: list[int] = []
    real = refinement.match_features

    def counted(a, b, config):  # type: ignore[no-untyped-def]
        calls.append(1)
        return real(a, b, config)

    monkeypatch.setattr(refinement, "match_features", counted)
    return calls


def _sweep(world, cam: VirtualCamera, stop: float, monkeypatch):  # type: ignore[no-untyped-def]
    town, _, gallery, extractor = world
    state = _start(town, extractor, gallery, cam)
    cfg = RefinementConfig(render_size=SIZE, extent_factors=(1.0, 2.0, 3.0), extent_stop=stop)
    state.views = wider_views(cam, IdealRenderer(town), cfg.extent_factors)
    calls = _counting_matches(monkeypatch)
    checks = verify_candidates(state, gallery, TileFeatureCache(), cfg)
    monkeypatch.undo()
    drawn = sum(r.drawn for _, r in state.views)  # the wider views are drawn when first matched
    return {v.tile_id: v for v in checks}, len(calls), drawn


def test_extent_sweep_stops_once_a_tile_verifies_clearly(world, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    _, true_xy, gallery, _ = world
    cam = VirtualCamera(np.eye(4), (true_xy[0] + 4, true_xy[1] - 3), 0.2, EXTENT, EXTENT, 100.0)
    every, n_every, drawn_every = _sweep(world, cam, 0.0, monkeypatch)
    swept, n_swept, drawn_swept = _sweep(world, cam, 3.0, monkeypatch)
    assert n_every == 3 * len(gallery.ids) and n_swept == len(gallery.ids)  # one extent of 3
    assert (drawn_every, drawn_swept) == (2, 0)
    for checks in (every, swept):
        assert checks["true"].verified and checks["true"].camera is not None
        assert checks["true"].view is not None
        assert checks["true"].view.extent_w == pytest.approx(EXTENT)
    assert swept["true"].match.inliers == every["true"].match.inliers


def test_extent_sweep_goes_on_until_a_tile_is_clear_then_agrees(world, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    _, true_xy, gallery, _ = world
    # The footprint a third of the tile's: its own extent verifies nothing clearly.
    cam = VirtualCamera(np.eye(4), (true_xy[0] + 8, true_xy[1] - 5), 0.9, EXTENT / 3,
                        EXTENT / 3, 100.0)  # fmt: skip
    every, n_every, _ = _sweep(world, cam, 0.0, monkeypatch)
    # a ratio no tile reaches: every extent is matched, the verdicts as without the sweep
    swept, n_swept, _ = _sweep(world, cam, 100.0, monkeypatch)
    assert n_swept == n_every == 3 * len(gallery.ids)
    assert every["true"].verified
    for t in every:
        a, b = every[t], swept[t]
        assert (a.match.inliers, a.view_index, a.verified, a.reason) == \
            (b.match.inliers, b.view_index, b.verified, b.reason)
