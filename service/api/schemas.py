"""Request and response models, one family per resource (Create / Public)."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

# SQLite hands back naive datetimes (stored as UTC): say so in the JSON, as PostgreSQL's do.
UTCDateTime = Annotated[
    datetime, AfterValidator(lambda d: d if d.tzinfo else d.replace(tzinfo=UTC))
]


class Prior(BaseModel):
    model_config = ConfigDict(extra="forbid")

    lat: float = Field(ge=-90, le=90)
    lon: float = Field(ge=-180, le=180)
    radius_m: float = Field(gt=0, description="Search radius around the prior, metres.")


class JobOptions(BaseModel):
    """The optional ``options`` form field of ``POST /jobs`` (JSON). Unknown keys are refused,
    so that a typo is a 422 and not a silently ignored setting."""

    model_config = ConfigDict(extra="forbid")

    views: int | None = Field(None, ge=1, le=500, description="N_v: drone views used.")
    iterations: int | None = Field(None, ge=0, le=50, description="T: refinement iterations.")
    extractor: str | None = Field(None, max_length=100, description="Global feature extractor.")
    mode: Literal["single", "mean", "render", "full"] | None = Field(
        None, description="Pipeline mode (Table III ablation): single, mean, render or full."
    )
    preset: Literal["paper", "cpu"] | None = Field(
        None, description="Named settings: the paper's (default) or measured CPU ones."
    )
    top_k: int | None = Field(None, ge=1, le=1000, description="K: candidates verified.")
    min_inliers: int | None = Field(None, ge=4, le=10000, description="N_m: inliers to verify.")
    fusion: Literal["none", "self", "cross", "both"] | None = Field(
        None, description="Consistency terms used by the feature fusion (Eq. 11)."
    )
    splat_iterations: int | None = Field(
        None, ge=1, le=30000, description="3DGS training steps (default: the measured CPU one)."
    )
    splat_max_gaussians: int | None = Field(
        None, ge=1000, le=5_000_000,
        description="3DGS Gaussian budget (default: 0.4 per training-image pixel).",
    )
    rerank: Literal["none", "inliers"] | None = Field(
        None, description="Final order: fused cosine (paper) or verified tiles first."
    )
    prior: Prior | None = Field(None, description="Approximate location to restrict retrieval.")


class JobCreated(BaseModel):
    id: str
    state: str
    status_url: str
    images: int = Field(description="Usable images extracted from the upload.")
    ignored: list[str] = Field(description="Members skipped, with the reason.")


class StageEvent(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    attempt: int
    stage: str
    started_at: UTCDateTime
    finished_at: UTCDateTime | None
    fraction: float
    message: str | None


class GeoFixPublic(BaseModel):
    lat: float
    lon: float
    uncertainty_m: float | None


class IterationPublic(BaseModel):
    iteration: int
    ranking: list[dict[str, Any]]
    inliers: dict[str, int]
    render_url: str | None


class JobResultPublic(BaseModel):
    mode: str | None
    top_tile_id: str | None
    top_score: float | None
    location: GeoFixPublic | None
    ranking: list[dict[str, Any]] = Field(description="Tiles best first: tile_id, score.")
    iterations: list[IterationPublic]
    timings: dict[str, float]
    notes: list[str]
    artefacts: dict[str, str] = Field(description="Large outputs, relative to the job dir.")
    payload: dict[str, Any] | None = Field(None, description="Raw result of admin jobs.")


class JobSummary(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: str
    kind: str
    state: Literal["queued", "reconstructing", "training", "retrieving", "indexing",
                   "removing", "succeeded", "failed", "cancelled"]
    progress: float
    iteration: int | None
    error: str | None
    created_at: UTCDateTime
    finished_at: UTCDateTime | None


class JobPublic(JobSummary):
    options: dict[str, Any]
    images: list[str]
    ignored: list[str]
    attempts: int
    started_at: UTCDateTime | None
    stage_timings: dict[str, float] = Field(description="Seconds per stage, latest attempt.")
    events: list[StageEvent]
    result: JobResultPublic | None


class JobsPublic(BaseModel):
    data: list[JobSummary]
    total: int
    limit: int
    offset: int


class GalleryPublic(BaseModel):
    count: int
    with_geo: int
    extractor: str | None
    index_type: str | None


class ReindexCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    path: str = Field(description="Gallery folder as the workers see it.")
    layout: Literal["university1652", "sues200", "folder"] | None = None
    csv: str | None = Field(None, description="Tile CSV (tile_id,lat,lon,extent_m), workers' path.")
    extractor: str | None = None


class AdminJobCreated(BaseModel):
    id: str
    status_url: str


class Health(BaseModel):
    status: Literal["ok", "degraded"]
    database: str
    broker: str


class EvaluationCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    dataset_path: str = Field(description="Dataset root as the workers see it.")
    layout: Literal["university1652", "sues200"]
    heights: list[Literal[150, 200, 250, 300]] | None = Field(
        None, description="SUES-200 flight heights (default 300); each is its own scene set.")
    options: JobOptions = Field(default_factory=JobOptions)


class EvaluationSceneResult(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    scene_id: str
    true_tile_id: str
    state: str
    attempts: int
    rank: int | None
    ap: float | None
    error_m: float | None
    error: str | None


class EvaluationPublic(BaseModel):
    id: str
    dataset_path: str
    layout: str
    options: dict[str, Any]
    state: str
    error: str | None
    created_at: UTCDateTime
    finished_at: UTCDateTime | None
    scenes: int
    counts: dict[str, int]
    progress: float
    metrics: dict[str, float | int | None] = Field(
        description="R@1, R@5, R@10 and AP in percent over finished scenes (University-1652 "
                    "definitions), queries, error_m_mean / error_m_median in metres.")
    scene_results: list[EvaluationSceneResult]
