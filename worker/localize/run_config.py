"""``PipelineConfig``: every setting of one localization, one field per row of the option table.

The table (``worker.options.OPTIONS``) stays the one source of each option's name, type,
default, bounds and help; the fields below repeat its names and types so that readers and type
checkers see them, and take each default from ``DEFAULTS`` (tests/test_options.py fails when
the two disagree).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from worker.localize.matching_verification import MatchingConfig
from worker.localize.refinement import RefinementConfig
from worker.options import DEFAULTS, resolve


@dataclass(frozen=True)
class PipelineConfig:
    """A job's options, validated (build it with ``from_options``); the help of each field is
    its row in ``worker.options.OPTIONS``."""

    preset: str = DEFAULTS["preset"]
    mode: str = DEFAULTS["mode"]
    views: int = DEFAULTS["views"]
    iterations: int = DEFAULTS["iterations"]
    top_k: int = DEFAULTS["top_k"]
    min_inliers: int = DEFAULTS["min_inliers"]
    fusion: str = DEFAULTS["fusion"]
    fusion_k: int = DEFAULTS["fusion_k"]  # 0: every survivor
    interpolation: float = DEFAULTS["interpolation"]
    lambda_s: float = DEFAULTS["lambda_s"]
    rerank: str = DEFAULTS["rerank"]
    render_size: int = DEFAULTS["render_size"]
    # None: "auto" (the trainer's own); splat_max_gaussians 0: "no budget".
    splat_iterations: int | None = DEFAULTS["splat_iterations"]
    splat_max_gaussians: int | None = DEFAULTS["splat_max_gaussians"]
    work_size: int = DEFAULTS["work_size"]
    sfm_sift: str = DEFAULTS["sfm_sift"]
    sfm_pairs: str = DEFAULTS["sfm_pairs"]
    splat_train_size: int = DEFAULTS["splat_train_size"]  # 0: the working images' size
    splat_stop_change: float = DEFAULTS["splat_stop_change"]  # 0: train every step
    seed: int = DEFAULTS["seed"]
    ranking_size: int = DEFAULTS["ranking_size"]
    extractor: str | None = DEFAULTS["extractor"]
    prior: dict[str, float] | None = DEFAULTS["prior"]
    initial: str = DEFAULTS["initial"]
    extent_factors: tuple[float, ...] = DEFAULTS["extent_factors"]
    extent_stop: float = DEFAULTS["extent_stop"]  # 0: every extent
    margin: float = DEFAULTS["margin"]
    centre_window: float = DEFAULTS["centre_window"]
    match_clahe: bool = DEFAULTS["match_clahe"]
    match_mutual: bool = DEFAULTS["match_mutual"]
    match_ratio: float = DEFAULTS["match_ratio"]
    match_tile_blur: float = DEFAULTS["match_tile_blur"]
    ground_mosaic: bool = DEFAULTS["ground_mosaic"]
    match_pool_views: bool = DEFAULTS["match_pool_views"]
    match_guided_k: int = DEFAULTS["match_guided_k"]
    match_frame_check: bool = DEFAULTS["match_frame_check"]
    orthophoto: bool = DEFAULTS["orthophoto"]
    drone_candidates: bool = DEFAULTS["drone_candidates"]
    render_candidates: bool = DEFAULTS["render_candidates"]
    fallback: str = DEFAULTS["fallback"]
    reuse: bool = DEFAULTS["reuse"]

    @classmethod
    def from_options(cls, options: dict[str, Any] | None) -> PipelineConfig:
        """Validated config from a job's JSON options; unknown keys are an error, not ignored.

        Defaults, then the preset's values, then the given ones (``None``: not given); every
        value is checked by its row of ``worker.options.OPTIONS`` (``OptionError``, a
        ``ValueError``, names the option and what it accepts).
        """
        return cls(**resolve(options))

    def refinement(self) -> RefinementConfig:
        return RefinementConfig(
            iterations=self.iterations,
            top_k=self.top_k,
            interpolation=self.interpolation,
            lambda_s=self.lambda_s,
            fusion=self.fusion,  # type: ignore[arg-type]  # one of FUSIONS, checked by the table
            fusion_k=self.fusion_k,
            matching=MatchingConfig(
                min_inliers=self.min_inliers, clahe=self.match_clahe, mutual=self.match_mutual,
                ratio=self.match_ratio, tile_blur=self.match_tile_blur,
                pool_views=self.match_pool_views, guided_k=self.match_guided_k,
                frame_check=self.match_frame_check,
            ),
            render_size=self.render_size,
            ranking_size=self.ranking_size,
            extent_factors=tuple(self.extent_factors),
            extent_stop=self.extent_stop,
            margin=self.margin,
            centre_window=self.centre_window or None,  # 0: off
        )
