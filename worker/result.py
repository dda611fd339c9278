"""The result of localizing one scene: printed by the CLI, stored by the service, evaluated.

Plain dataclasses with a JSON form, so the pipeline, the Celery task and the API agree on one shape.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Protocol


@dataclass(frozen=True)
class TileScore:
    tile_id: str
    score: float
    # The tile's geo-reference (None when the gallery has none): centre, side in metres, and its
    # rotation from north-up in degrees, counter-clockwise (see worker.geo.tile_pixel_to_latlon).
    lat: float | None = None
    lon: float | None = None
    extent_m: float | None = None
    rotation_deg: float | None = None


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
    # tile_id -> verified inliers. Iteration t > 0 verifies the top-K tiles of iteration t-1's
    # ranking against iteration t-1's render (paper §III-B.1).
    inliers: dict[str, int] = field(default_factory=dict)
    camera: dict[str, Any] = field(default_factory=dict)  # virtual camera as JSON
    render_path: str | None = None  # 384x384 PNG of the selected render, relative to the job dir
    # tiles whose candidate camera survived matching and pose verification at this iteration
    accepted: list[str] = field(default_factory=list)
    # tile_id -> PNG of the verification of this iteration's views against the tile, with its
    # inlier lines (relative to the job dir), for the top candidates and the best-verified tile
    # (worker.localize.match_picture.verification_pictures)
    match_pictures: dict[str, str] = field(default_factory=dict)
    # tile_id -> what that picture shows: inliers, matches, view ("splat" / "mosaic"),
    # extent_factor, verified, accepted, verdict (the very verification the run made)
    match_views: dict[str, dict[str, Any]] = field(default_factory=dict)
    mosaic_path: str | None = None  # the ground mosaic at this iteration's camera, if made

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


# Version of the JSON form: 2 added the tiles' coordinates, accepted tiles, match pictures and
# the provenance fields below (1: results stored before, which load with those empty); 3 the
# match pictures' views (match_views) and the per-iteration ground mosaic.
SCHEMA_VERSION = 3


@dataclass
class LocalizationResult:
    mode: str
    ranking: list[TileScore]  # after the last iteration, best first
    location: GeoFix | None
    iterations: list[IterationRecord]
    timings: dict[str, float] = field(default_factory=dict)  # stage -> seconds; train_steps
    notes: list[str] = field(default_factory=list)  # e.g. "SfM failed: single-image fallback"
    # Provenance, filled by with_provenance: what produced this result.
    schema_version: int = SCHEMA_VERSION
    package_version: str | None = None
    options: dict[str, Any] = field(default_factory=dict)  # effective PipelineConfig
    extractor_id: str | None = None  # the gallery's global feature extractor

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> LocalizationResult:
        return cls(
            mode=data["mode"],
            ranking=[_tile_score(t) for t in data["ranking"]],
            location=GeoFix(**data["location"]) if data.get("location") else None,
            iterations=[
                IterationRecord(
                    iteration=it["iteration"],
                    ranking=[_tile_score(t) for t in it["ranking"]],
                    inliers=dict(it.get("inliers", {})),
                    camera=dict(it.get("camera", {})),
                    render_path=it.get("render_path"),
                    accepted=list(it.get("accepted", [])),
                    match_pictures=dict(it.get("match_pictures", {})),
                    match_views=dict(it.get("match_views", {})),
                    mosaic_path=it.get("mosaic_path"),
                )
                for it in data["iterations"]
            ],
            timings=dict(data.get("timings", {})),
            notes=list(data.get("notes", [])),
            schema_version=int(data.get("schema_version", 1)),
            package_version=data.get("package_version"),
            options=dict(data.get("options") or {}),
            extractor_id=data.get("extractor_id"),
        )


_TILE_FIELDS = ("tile_id", "score", "lat", "lon", "extent_m", "rotation_deg")


def _tile_score(data: dict[str, Any]) -> TileScore:
    return TileScore(**{k: data[k] for k in _TILE_FIELDS if k in data})


class TileGeo(Protocol):
    """What a gallery knows of a tile's place (worker.localize.geofix.TileGeoRef has it)."""

    lat: float
    lon: float
    extent_m: float
    rotation_deg: float


def with_tile_geo(
    result: LocalizationResult, georef: Callable[[str], TileGeo | None]
) -> LocalizationResult:
    """A copy of ``result`` whose ranked tiles (final and per iteration) carry their lat, lon,
    extent and rotation, looked up once per tile with ``georef`` (None: the tile has none)."""
    cache: dict[str, TileGeo | None] = {}

    def fill(scores: list[TileScore]) -> list[TileScore]:
        out = []
        for s in scores:
            if s.tile_id not in cache:
                cache[s.tile_id] = georef(s.tile_id)
            g = cache[s.tile_id]
            out.append(s if g is None else replace(
                s, lat=float(g.lat), lon=float(g.lon), extent_m=float(g.extent_m),
                rotation_deg=float(g.rotation_deg or 0.0)))
        return out

    return replace(
        result,
        ranking=fill(result.ranking),
        iterations=[replace(it, ranking=fill(it.ranking)) for it in result.iterations],
    )


def package_version() -> str | None:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("geoloc")
    except PackageNotFoundError:  # running from a source tree that was never installed
        return None


def with_provenance(
    result: LocalizationResult, options: dict[str, Any], extractor_id: str | None
) -> LocalizationResult:
    """A copy of ``result`` that says what produced it: this schema and package version, the
    effective options (every PipelineConfig field) and the extractor id."""
    return replace(result, schema_version=SCHEMA_VERSION, package_version=package_version(),
                   options=dict(options), extractor_id=extractor_id)
