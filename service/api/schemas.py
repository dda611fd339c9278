"""Request and response models, one family per resource (Create / Public)."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, create_model

from worker import options

# SQLite hands back naive datetimes (stored as UTC): say so in the JSON, as PostgreSQL's do.
UTCDateTime = Annotated[
    datetime, AfterValidator(lambda d: d if d.tzinfo else d.replace(tzinfo=UTC))
]


class Prior(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    lat: float = Field(ge=options.PRIOR_LAT[0], le=options.PRIOR_LAT[1])
    lon: float = Field(ge=options.PRIOR_LON[0], le=options.PRIOR_LON[1])
    radius_m: float = Field(gt=0, le=options.PRIOR_MAX_RADIUS_M,
                            description="Search radius around the prior, metres.")


def _checked(option: options.Option) -> Any:
    """The raw JSON value checked by the option's own ``check`` (the sentence CLI and worker
    give too), then kept as sent: ``"auto"`` must not turn into ``None`` ("not given")."""

    def check(value: Any) -> Any:
        if value is not None:
            option.check(value)
        return value

    return BeforeValidator(check)


def _job_option_field(o: options.Option) -> tuple[Any, Any]:
    base: Any = {"int": int, "float": float, "floats": list[float], "str": str, "bool": bool,
                 "prior": Prior,
                 "choice": Literal[o.choices] if o.choices else str}[o.kind]  # type: ignore[valid-type]
    words = tuple(v for v in o.special if isinstance(v, str))
    if words:
        base = base | Literal[words]  # type: ignore[valid-type]
    extra: dict[str, Any] = {"default": o.default}
    if o.kind == "floats":
        extra.update(default=list(o.default), minItems=1, maxItems=o.max_items,
                     items={"type": "number", "minimum": o.min, "maximum": o.max})
    else:
        if o.min is not None:
            extra["minimum"] = o.min
        if o.max is not None:
            extra["maximum"] = o.max
    if o.max_length is not None:
        extra["maxLength"] = o.max_length
    desc = o.help
    if o.kind in ("int", "float", "floats"):
        desc += f" Accepts {o.bounds_text()}."
    if o.default is None and o.none_means:
        desc += f" Default: {o.none_means}."
    if o.name in options.PAPER and options.PAPER[o.name] != o.default:
        desc += f" Paper preset: {options.PAPER[o.name]}."
    return Annotated[base | None, _checked(o)], Field(None, description=desc,
                                                      json_schema_extra=extra)


# The optional ``options`` form field of ``POST /jobs`` (JSON), one field per row of
# ``worker.options.OPTIONS`` that the API exposes. A field left out (or null) is "not given":
# the preset's value, then the table's default, applies (the schema's ``default`` says which).
# Unknown keys are refused, so that a typo is a 422 and not a silently ignored setting.
JobOptions = create_model(
    "JobOptions",
    __config__=ConfigDict(extra="forbid", allow_inf_nan=False),
    __doc__="Options of a localization job; every one is also a `geoloc localize` flag.",
    **{o.name: _job_option_field(o) for o in options.on("api")},
)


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
    accepted: list[str] = Field(default_factory=list, description=(
        "Tiles whose candidate camera passed matching and pose verification."))
    match_views: dict[str, dict[str, Any]] = Field(default_factory=dict, description=(
        "Tile id -> the verification of this iteration's views its match picture shows: "
        "inliers, matches, view (splat or mosaic), extent_factor, verified, accepted, verdict."))
    match_pictures: dict[str, str] = Field(default_factory=dict, description=(
        "Tile id -> URL of that match picture."))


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
    iteration_ranks: list[int | None] | None = Field(
        description="Rank of the true tile after each iteration, T=0 first (null inside: not "
                    "retrieved at that T); null if unknown (scene not finished, or stored before "
                    "per-iteration ranks were kept).")
    started_at: UTCDateTime | None = Field(description="When its last attempt was claimed.")
    finished_at: UTCDateTime | None
    error: str | None


class EvaluationEta(BaseModel):
    seconds: float | None = Field(
        description="Estimated seconds until the last scene finishes: the scenes left times the "
                    "mean measured scene time (less what running scenes have done), over the "
                    "scenes running now; null while unknown, 0 when nothing is left.")
    scene_seconds_mean: float | None = Field(
        description="Mean claim-to-finish seconds of the finished scenes with both times.")
    timed_scenes: int = Field(description="Finished scenes that mean is over.")
    workers: int = Field(description="Scenes running now, one per busy worker.")


class IterationRecall(BaseModel):
    scenes: int = Field(description="Succeeded scenes with per-iteration ranks stored.")
    unknown: int = Field(description="Succeeded scenes stored without them (left out).")
    values: list[float] = Field(description="R@1 in percent at T=0, T=1, ... over `scenes`.")
    final: float | None = Field(
        description="R@1 in percent of the final ranking (after the re-rank) over `scenes`.")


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
    eta: EvaluationEta
    r1_per_iteration: IterationRecall
    scene_results: list[EvaluationSceneResult]
