"""The final order of a query's tiles: the re-ranking by verified inliers against the last
iteration's renders, and the fusion of the render's and the drone images' rankings."""

from __future__ import annotations

from collections.abc import Sequence

from worker.localize.matching_verification import TileFeatureCache
from worker.localize.refinement import (
    Hit,
    IterationState,
    RefinementConfig,
    TileGallery,
    Verification,
    verify_candidates,
)


def rerank_by_inliers(
    state: IterationState,
    gallery: TileGallery,
    cache: TileFeatureCache,
    config: RefinementConfig,
    fallback: list[Hit] | None = None,
) -> tuple[list[Hit], dict[str, int], list[Verification]]:
    """Final re-ranking (our option, not the paper's): the candidate tiles that pass matching
    verification against the final render(s) move to the front, most inliers first; the rest
    keep the order of ``fallback`` (default: the state's own fused-cosine ranking). Global
    descriptors without training often leave the true tile a few ranks down while its verified
    inliers stand far above every wrong tile's.
    """
    if state.checks is None:
        state.checks = verify_candidates(state, gallery, cache, config)
    checks = state.checks
    inliers = {v.tile_id: v.match.inliers for v in checks}
    verified = sorted((v for v in checks if v.verified), key=lambda v: -v.match.inliers)
    front = {v.tile_id for v in verified}
    order = fallback if fallback is not None else state.ranking
    by_id = {h.tile_id: h for h in [*state.ranking, *state.extra, *order]}
    ranking = [by_id[v.tile_id] for v in verified] + [
        h for h in order if h.tile_id not in front
    ]
    return ranking, inliers, checks


def fuse_rankings(rankings: Sequence[Sequence[Hit]], k: float = 10.0) -> list[Hit]:
    """Reciprocal-rank fusion: a tile ranked well by any of the rankings stays near the top, so
    a render that looks nothing like the tiles cannot bury what the drone images retrieved."""
    score: dict[str, float] = {}
    hits: dict[str, Hit] = {}
    for ranking in rankings:
        for r, h in enumerate(ranking):
            score[h.tile_id] = score.get(h.tile_id, 0.0) + 1.0 / (k + r + 1)
            hits.setdefault(h.tile_id, h)
    order = sorted(score, key=lambda t: -score[t])
    return [hits[t] for t in order]  # each keeps its cosine score for display
