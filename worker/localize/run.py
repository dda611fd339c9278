"""What every step of one ``localize_scene`` call shares: the mode's plan, decided once at the
start, the run's records, its error and its image files."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from worker.errors import StageError
from worker.images import read_image, write_image
from worker.localize.refinement import Hit
from worker.localize.run_config import PipelineConfig
from worker.result import GeoFix, IterationRecord, LocalizationResult, TileScore

# progress(stage, fraction, detail); what it returns is ignored.
Progress = Callable[[str, float, dict[str, Any]], object]


class PipelineError(StageError):
    """The scene cannot be localized; the message is the reason stored with the job."""


@dataclass(frozen=True)
class ModePlan:
    """What a mode of the paper's Table III does; the steps ask this, not the mode's name."""

    name: str
    # SfM, ground plane, T_0 and splats (render, full); else the drone images are all the
    # evidence (single, mean), as they are when the reconstruction fails.
    reconstructs: bool
    # f_0 is the drone images' mean feature whatever ``initial`` says (mean).
    mean_query: bool
    # Matching verification: the T=0 state's views, refinement (Eq. 9-11) and the re-rank by
    # inliers (full).
    verifies: bool


MODE_PLANS: dict[str, ModePlan] = {
    "single": ModePlan("single", reconstructs=False, mean_query=False, verifies=False),
    "mean": ModePlan("mean", reconstructs=False, mean_query=True, verifies=False),
    "render": ModePlan("render", reconstructs=True, mean_query=False, verifies=False),
    "full": ModePlan("full", reconstructs=True, mean_query=False, verifies=True),
}


@dataclass
class Run:
    """One ``localize_scene`` call: the config and its mode's plan, where artefacts go, the
    progress callback, and the timings, notes and per-iteration records it builds up."""

    cfg: PipelineConfig
    plan: ModePlan
    work_dir: Path
    report: Progress
    device: str
    timings: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    iterations: list[IterationRecord] = field(default_factory=list)

    def result(self, mode: str, ranking: list[Hit], location: GeoFix | None) -> LocalizationResult:
        return LocalizationResult(mode, scores(ranking), location, self.iterations,
                                  self.timings, self.notes)


def scores(hits: list[Hit]) -> list[TileScore]:
    return [TileScore(h.tile_id, float(h.score)) for h in hits]


def read_rgb(path: Path) -> np.ndarray:
    bgr = read_image(path)
    if bgr is None:
        raise PipelineError(f"cannot read image {path}")
    return np.ascontiguousarray(bgr[..., ::-1])


def save_png(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not write_image(path, rgb[..., ::-1]):
        raise PipelineError(f"cannot write {path}")
