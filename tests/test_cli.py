from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from service.cli import cli
from service.commands._process import stop_group

GEOLOC = Path(sys.executable).parent / "geoloc"  # the installed console script


def test_help_lists_commands() -> None:
    result = CliRunner().invoke(cli, ["--help"])
    assert result.exit_code == 0
    assert "config" in result.output and "demo" in result.output


def test_console_script_is_installed() -> None:
    """The ``geoloc`` script that ``pip install`` put beside the interpreter (the project's
    ``[project.scripts]`` entry), not ``python -m``."""
    assert GEOLOC.is_file(), f"no console script at {GEOLOC}: is the project installed?"
    out = subprocess.run([str(GEOLOC), "--help"], capture_output=True, text=True, check=True)
    assert out.stdout.startswith("Usage: geoloc ") and "localize" in out.stdout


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


# --- a fresh data folder: every command works or says what to do, never a traceback ----------



def _fresh_env(tmp_path: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("GEOLOC_")}
    env["GEOLOC_DATA_DIR"] = str(tmp_path / "fresh-data")
    return env


def _run(tmp_path: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    out = subprocess.run([str(GEOLOC), *args], capture_output=True, text=True,
                         env=_fresh_env(tmp_path), timeout=timeout)
    assert "Traceback" not in out.stdout + out.stderr, out.stdout + out.stderr
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run_until(tmp_path: Path, args: list[str], ready: Callable[[str], bool],
               timeout: float = 120) -> str:
    """Start a long-running command, wait until ``ready(output so far)``, stop it (SIGTERM)."""
    log = tmp_path / "out.log"
    with open(log, "w") as f:
        p = subprocess.Popen([str(GEOLOC), *args], stdout=f, stderr=subprocess.STDOUT,
                             env=_fresh_env(tmp_path), start_new_session=True)
    try:
        deadline = time.monotonic() + timeout
        while not ready(log.read_text()):
            assert p.poll() is None, f"exited {p.returncode}: {log.read_text()}"
            assert time.monotonic() < deadline, f"not ready in {timeout} s: {log.read_text()}"
            time.sleep(0.5)
    finally:
        stop_group(p, grace_s=30)
    text = log.read_text()
    assert "Traceback" not in text, text
    return text


def _fresh_config(tmp_path: Path) -> None:
    out = _run(tmp_path, "config")
    assert out.returncode == 0 and f"GEOLOC_DATA_DIR={tmp_path / 'fresh-data'}" in out.stdout


NO_GALLERY = "no gallery in `$GEOLOC_DATA_DIR` ({}): index one with `geoloc index-gallery "


def _fresh_localize(tmp_path: Path) -> None:
    scene = tmp_path / "scene"
    scene.mkdir()
    out = _run(tmp_path, "localize", str(scene))
    assert out.returncode == 2, out.stderr
    assert NO_GALLERY.format(tmp_path / "fresh-data") + "PATH`" in out.stderr


def _fresh_evaluate(tmp_path: Path) -> None:
    out = _run(tmp_path, "evaluate", str(tmp_path), "--layout", "university1652",
               "--out", str(tmp_path / "eval"))
    assert out.returncode == 2, out.stderr
    assert NO_GALLERY.format(tmp_path / "fresh-data") in out.stderr


def _fresh_synth(tmp_path: Path) -> None:
    out = _run(tmp_path, "synth", str(tmp_path / "town"), "--scenes", "1", "--views", "3",
               "--size", "64", "--distractors", "1")
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "town" / "test" / "gallery_satellite.csv").is_file()


def _fresh_index_gallery(tmp_path: Path) -> None:
    out = _run(tmp_path, "index-gallery", str(tmp_path / "nowhere"))
    assert out.returncode == 1 and "nowhere is not a directory" in out.stderr
    _fresh_synth(tmp_path)
    out = _run(tmp_path, "index-gallery", str(tmp_path / "town" / "test"))
    assert out.returncode == 0, out.stderr
    assert "gallery now holds 2 tiles" in out.stdout
    # With the gallery indexed, localize gets past the first-run check to the scene itself.
    scene = tmp_path / "empty-scene"
    scene.mkdir()
    out = _run(tmp_path, "--quiet", "localize", str(scene))
    assert out.returncode == 1 and "no gallery" not in out.stderr and out.stderr.strip()


def _fresh_serve(tmp_path: Path) -> None:
    import urllib.request

    port = _free_port()

    def healthy(_: str) -> bool:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=2) as r:
                return r.status == 200
        except OSError:
            return False

    _run_until(tmp_path, ["serve", "--port", str(port)], healthy)


def _fresh_worker(tmp_path: Path) -> None:
    _run_until(tmp_path, ["worker"], lambda text: " ready." in text)


def _fresh_weights(tmp_path: Path) -> None:
    out = _run(tmp_path, "weights", "list")
    assert out.returncode == 0 and "dinov2_vitb14" in out.stdout and "absent" in out.stdout
    out = _run(tmp_path, "weights", "fetch", "dinov2_nonsense")  # refused before any network
    assert out.returncode == 1 and "unknown DINOv2 checkpoint" in out.stderr


def _fresh_api_key(tmp_path: Path) -> None:
    out = _run(tmp_path, "api-key", "list")
    assert out.returncode == 0 and "no API clients" in out.stdout + out.stderr
    out = _run(tmp_path, "api-key", "revoke", "nobody")
    assert out.returncode == 1 and "no active API client named 'nobody'" in out.stderr
    out = _run(tmp_path, "api-key", "create", "laptop")
    assert out.returncode == 0 and out.stdout.strip()


def _fresh_demo(tmp_path: Path) -> None:
    out = _run(tmp_path, "demo", "--port", str(_free_port()), timeout=1800)
    print(out.stdout)  # shown with -s: the demo's own report
    assert out.returncode == 0, out.stdout + out.stderr
    assert "is at rank 1" in out.stdout and "error of the fix:" in out.stdout


FRESH_RUNS: dict[str, Any] = {
    "config": _fresh_config,
    "localize": _fresh_localize,
    "evaluate": _fresh_evaluate,
    "synth": _fresh_synth,
    "index-gallery": _fresh_index_gallery,
    "serve": _fresh_serve,
    "worker": _fresh_worker,
    "weights": _fresh_weights,
    "api-key": _fresh_api_key,
    "demo": pytest.param(_fresh_demo, marks=pytest.mark.slow),
}


def test_every_command_has_a_fresh_data_folder_run() -> None:
    assert set(cli.commands) == set(FRESH_RUNS), "add the new command's case to FRESH_RUNS"


@pytest.mark.parametrize("run", FRESH_RUNS.values(), ids=FRESH_RUNS.keys())
def test_command_on_a_fresh_data_folder(run: Callable[[Path], None], tmp_path: Path) -> None:
    run(tmp_path)


def test_version_flag_runs_from_the_console_script(tmp_path: Path) -> None:
    from importlib.metadata import version

    out = _run(tmp_path, "--version")
    assert out.returncode == 0 and out.stdout.strip() == f"geoloc {version('geoloc')}"


def _training_run(report: Callable[[str, float, dict], None]) -> None:
    report("reconstructing", 0.0, {})
    report("reconstructing", 1.0, {"images": 20})
    report("training", 0.0, {"iterations": 400})
    for it in range(8, 401, 8):  # the pipeline reports training 50 times
        report("training", it / 400, {"iteration": it, "loss": 0.1, "gaussians": 1000 + it})
    report("training", 1.0, {"gaussians": 1400})
    for it in range(3):
        report("retrieving", it / 2, {"iteration": it})


def test_localize_progress_is_one_bar_not_fifty_lines(capsys) -> None:  # type: ignore[no-untyped-def]
    from service.commands.localize import ProgressReport

    report = ProgressReport()
    _training_run(report)
    report.close()
    err = capsys.readouterr().err
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip()]
    assert sum("training" in ln for ln in err.split("\n")) == 1  # one bar, redrawn in place
    assert "400/400" in err and "step" in err  # it ends full, with a rate for the ETA
    assert [ln.strip() for ln in lines if ln.startswith("  iteration")] == [
        "iteration 0", "iteration 1", "iteration 2"]

    quiet = ProgressReport(quiet=True)
    _training_run(quiet)
    assert capsys.readouterr().err == ""
