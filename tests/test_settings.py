from __future__ import annotations

from pathlib import Path

import pytest
import torch
from pydantic import ValidationError

from service.config import Settings


def test_defaults_are_embedded(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GEOLOC_DATA_DIR", str(tmp_path))
    s = Settings()
    assert s.data_dir == tmp_path
    assert s.resolved_database_url == f"sqlite:///{tmp_path.resolve()}/geoloc.sqlite3"
    assert s.resolved_broker_url.startswith("sqla+sqlite:///")
    assert s.device == "auto"
    assert s.resolved_device == ("cuda" if torch.cuda.is_available() else "cpu")
    assert s.extractor == "offline"
    assert s.weights is None


def test_env_overrides(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GEOLOC_DATABASE_URL", "postgresql+psycopg://root@127.0.0.1/test")
    monkeypatch.setenv("GEOLOC_BROKER_URL", "redis://127.0.0.1:6379/0")
    monkeypatch.setenv("GEOLOC_DEVICE", "cuda")
    monkeypatch.setenv("GEOLOC_EXTRACTOR", "dinov2_vits14")
    monkeypatch.setenv("GEOLOC_WEIGHTS", "/models/dinov2_vits14.pth")
    s = Settings()
    assert s.resolved_database_url == "postgresql+psycopg://root@127.0.0.1/test"
    assert s.resolved_broker_url == "redis://127.0.0.1:6379/0"
    assert s.resolved_device == "cuda"
    assert s.extractor == "dinov2_vits14"
    assert s.weights == Path("/models/dinov2_vits14.pth")


def test_empty_urls_mean_embedded_default(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GEOLOC_DATABASE_URL", "  ")
    assert Settings().database_url is None


def test_bad_device_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GEOLOC_DEVICE", "tpu")
    with pytest.raises(ValidationError, match="device"):
        Settings()


def test_production_refuses_placeholder_token(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GEOLOC_ENVIRONMENT", "production")
    monkeypatch.setenv("GEOLOC_ADMIN_TOKEN", "changethis")
    with pytest.raises(ValidationError, match="ADMIN_TOKEN"):
        Settings()
    monkeypatch.setenv("GEOLOC_ADMIN_TOKEN", "s3cret-long-token")
    assert Settings().admin_token == "s3cret-long-token"


@pytest.mark.parametrize("token", ["", " ", "\t\n", " s3cret-but-padded "])
def test_production_refuses_blank_or_padded_token(monkeypatch: pytest.MonkeyPatch,
                                                  token: str) -> None:
    monkeypatch.setenv("GEOLOC_ENVIRONMENT", "production")
    monkeypatch.setenv("GEOLOC_ADMIN_TOKEN", token)
    with pytest.raises(ValidationError, match="ADMIN_TOKEN"):
        Settings()


def test_allowed_hosts_from_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GEOLOC_ALLOWED_HOSTS", "geo.example, api.example")
    assert Settings().allowed_hosts == ["geo.example", "api.example"]
    monkeypatch.setenv("GEOLOC_ALLOWED_HOSTS", '["a.example"]')
    assert Settings().allowed_hosts == ["a.example"]
