from __future__ import annotations

import subprocess
import sys

from click.testing import CliRunner

from service.cli import cli


def test_help_lists_commands() -> None:
    result = CliRunner().invoke(cli, ["--help"])
    assert result.exit_code == 0
    assert "config" in result.output and "demo" in result.output


def test_console_script_is_installed() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "service.cli", "--help"], capture_output=True, text=True, check=True
    )
    assert "Usage:" in out.stdout


def test_config_honours_env(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv("GEOLOC_EXTRACTOR", "dinov2_vitb14")
    monkeypatch.setenv("GEOLOC_ADMIN_TOKEN", "secret")
    result = CliRunner().invoke(cli, ["config"])
    assert result.exit_code == 0, result.output
    assert "GEOLOC_EXTRACTOR=dinov2_vitb14" in result.output
    assert "secret" not in result.output


def test_invalid_settings_exit_with_message(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv("GEOLOC_DEVICE", "tpu")
    result = CliRunner().invoke(cli, ["config"])
    assert result.exit_code == 1
    assert "invalid GEOLOC_ settings" in result.output
