"""The result of localizing one scene: printed by the CLI, stored by the service, evaluated.

Plain dataclasses with a JSON form, so the pipeline, the Celery task and the API agree on one shape.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any


@dataclass(frozen=True)
class TileScore:
    tile_id: str
    score: float


@dataclass(frozen=True)
class GeoFix:
    """Metric geo-location of the scene centre, mapped into the top tile's geo-reference."""

    lat: float
    lon: float
    uncertainty_m: float


@dataclass
class IterationRecord:
    iteration: int  # 0 is the initial render (T=0)
    ranking: list[TileScore]
    inliers: dict[str, int] = field(default_factory=dict)  # tile_id -> verified inliers
    camera: dict[str, Any] = field(default_factory=dict)  # virtual camera as JSON
    render_path: str | None = None  # 384x384 PNG of the selected render, relative to the job dir

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class LocalizationResult:
    mode: str
    ranking: list[TileScore]  # after the last iteration, best first
    location: GeoFix | None
    iterations: list[IterationRecord]
    timings: dict[str, float] = field(default_factory=dict)  # stage -> seconds
    notes: list[str] = field(default_factory=list)  # e.g. "SfM failed: single-image fallback"

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> LocalizationResult:
        return cls(
            mode=data["mode"],
            ranking=[TileScore(**t) for t in data["ranking"]],
            location=GeoFix(**data["location"]) if data.get("location") else None,
            iterations=[
                IterationRecord(
                    iteration=it["iteration"],
                    ranking=[TileScore(**t) for t in it["ranking"]],
                    inliers=dict(it.get("inliers", {})),
                    camera=dict(it.get("camera", {})),
                    render_path=it.get("render_path"),
                )
                for it in data["iterations"]
            ],
            timings=dict(data.get("timings", {})),
            notes=list(data.get("notes", [])),
        )
