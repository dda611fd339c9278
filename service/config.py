"""The one settings object of the project, read from ``GEOLOC_*`` environment variables.

Every entry point (CLI, API, Celery worker, benchmarks) reads configuration through
:func:`get_settings`; pipeline modules take typed configs as arguments and never read the
environment themselves.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="GEOLOC_", extra="ignore")

    data_dir: Path = Field(
        Path("./data"),
        description="Gallery index, job artefacts and the default SQLite files live here.",
    )
    database_url: str | None = Field(
        None,
        description="SQLAlchemy URL; default: SQLite file <data_dir>/geoloc.sqlite3.",
    )
    broker_url: str | None = Field(
        None,
        description=(
            "Celery broker URL (e.g. redis://127.0.0.1:6379/0); default: kombu's SQLAlchemy "
            "transport on <data_dir>/broker.sqlite3, which needs no server."
        ),
    )
    device: Literal["cpu", "cuda", "auto"] = Field(
        "auto", description="Where rendering and feature extraction run."
    )
    extractor: str = Field(
        "offline", description="Global feature extractor name (see `geoloc extractors`)."
    )
    weights: Path | None = Field(
        None,
        description=(
            "Local DINOv2 checkpoint file or directory; default: what `geoloc weights fetch` "
            "stored in <data_dir>/weights, else the torch-hub or Hugging Face cache."
        ),
    )
    tile_features: bool = Field(
        True,
        description="Store each gallery tile's local features when indexing (verification's "
                    "tile side made once, not per query; about 0.1 MB a tile).",
    )
    admin_token: str | None = Field(
        None, description="Bearer token for admin API routes; unset disables them."
    )
    environment: Literal["development", "production"] = "development"
    require_api_keys: bool | None = Field(
        None,
        description="Whether /jobs, a job's files and the web pages need an API key (keys "
                    "from `geoloc api-key create`; 'Authorization: Bearer <key>', or the "
                    "/ui/login cookie); default: yes in production, no in development.",
    )
    datasets_dir: Path | None = Field(
        None,
        description="The only folder POST /evaluations may read datasets from (as the workers "
                    "see it); unset disables evaluations through the API.",
    )
    # Upload caps of POST /jobs: the body is streamed to disk and the zip checked member by member
    # against these before anything is extracted (zip bombs, oversize archives).
    upload_max_bytes: int = Field(1 << 30, gt=0, description="Largest accepted upload (bytes).")
    upload_max_unzipped_bytes: int = Field(
        4 << 30, gt=0, description="Largest total uncompressed size of an uploaded zip (bytes)."
    )
    upload_max_members: int = Field(1000, gt=0, description="Most members in an uploaded zip.")
    upload_max_image_pixels: int = Field(
        50_000_000, gt=0,
        description="Most pixels of one uploaded image, read from its header before decoding.",
    )
    task_soft_time_limit_s: int = Field(
        4 * 3600, gt=0,
        description="Seconds a job may run before it is failed with SoftTimeLimitExceeded.",
    )
    task_time_limit_s: int = Field(
        4 * 3600 + 600, gt=0,
        description="Seconds after which a job's worker process is killed (past the soft "
                    "limit; must stay below the broker's 6 h visibility timeout).",
    )
    public_base_url: str | None = Field(
        None,
        description=(
            "Base of the absolute URLs the API returns (e.g. https://geoloc.example.org). "
            "Unset: the request's own base when its Host is in GEOLOC_ALLOWED_HOSTS, else "
            "URLs relative to the API root (never a host the client made up)."
        ),
    )
    allowed_hosts: Annotated[list[str], NoDecode] = Field(
        ["localhost", "127.0.0.1", "::1"],
        description="Host names whose requests get absolute URLs built from their Host header "
                    "(JSON list or comma-separated), when GEOLOC_PUBLIC_BASE_URL is unset.",
    )

    @field_validator("database_url", "broker_url", mode="before")
    @classmethod
    def _empty_is_unset(cls, v: object) -> object:
        return None if isinstance(v, str) and not v.strip() else v

    @field_validator("allowed_hosts", mode="before")
    @classmethod
    def _comma_separated(cls, v: object) -> object:
        if isinstance(v, str):
            if v.strip().startswith("["):
                return json.loads(v)
            return [h.strip() for h in v.split(",") if h.strip()]
        return v

    @model_validator(mode="after")
    def _time_limits_in_order(self) -> Settings:
        if self.task_time_limit_s <= self.task_soft_time_limit_s:
            raise ValueError("GEOLOC_TASK_TIME_LIMIT_S must exceed GEOLOC_TASK_SOFT_TIME_LIMIT_S")
        return self

    @model_validator(mode="after")
    def _no_placeholder_secrets_in_production(self) -> Settings:
        if self.environment == "production" and (
            (self.admin_token or "").strip() in ("", "changethis")
            or self.admin_token != (self.admin_token or "").strip()
        ):
            raise ValueError("GEOLOC_ADMIN_TOKEN must be set to a real secret in production "
                             "(not blank, no surrounding whitespace)")
        return self

    @property
    def api_keys_required(self) -> bool:
        if self.require_api_keys is not None:
            return self.require_api_keys
        return self.environment == "production"

    @property
    def resolved_database_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'geoloc.sqlite3').resolve()}"

    @property
    def resolved_broker_url(self) -> str:
        if self.broker_url:
            return self.broker_url
        return f"sqla+sqlite:///{(self.data_dir / 'broker.sqlite3').resolve()}"

    @property
    def resolved_device(self) -> str:
        if self.device != "auto":
            return self.device
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"

    @property
    def gallery_dir(self) -> Path:
        return self.data_dir / "gallery"

    @property
    def weights_dir(self) -> Path:
        """Where ``geoloc weights fetch`` stores checkpoints (with their SHA-256 records)."""
        return self.data_dir / "weights"

    @property
    def jobs_dir(self) -> Path:
        return self.data_dir / "jobs"


@lru_cache
def get_settings() -> Settings:
    return Settings()
