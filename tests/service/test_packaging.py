"""The wheel is what the Dockerfile installs: built (compiling the rasterizer's AVX2 kernels),
installed into a fresh virtual env (not editable, run from outside the repo), ``geoloc serve``
migrates a fresh database and answers /healthz."""

from __future__ import annotations

import os
import shutil
import site
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_wheel_installs_and_serves_on_a_fresh_database(tmp_path: Path) -> None:
    src = tmp_path / "src"  # build from a copy: no build/ or egg-info left in the checkout
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(
        ".venv", ".git", "data", "__pycache__", "*.egg-info", "build", ".pytest_cache",
        ".hypothesis", ".ruff_cache", "bench", "tests", "*.so"))
    run = {"check": True, "capture_output": True, "text": True, "timeout": 300}
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                    "--no-index", "-w", str(tmp_path / "dist"), str(src)], **run)
    wheel = next((tmp_path / "dist").glob("geoloc-*.whl"))
    import zipfile

    names = zipfile.ZipFile(wheel).namelist()
    assert "service/migrations/env.py" in names
    assert "service/migrations/script.py.mako" in names
    assert any(n.startswith("service/migrations/versions/0004_") for n in names)
    for ext in ("worker/splat/_composite.", "worker/splat/_project.", "worker/localize/_nearest."):
        assert any(n.startswith(ext) and n.endswith(".so") for n in names), ext

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], **run)
    py = venv / "bin" / "python"
    fresh_site = Path(subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        **run).stdout.strip())
    # The dependencies come from this test's environment (offline and fast); the project itself
    # only from the wheel: a plain path line does not run the editable install's finder.
    (fresh_site / "deps.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps",
                    "--no-index", str(wheel)], **run)
    where = subprocess.run([str(py), "-c", "import service.db as d; print(d.__file__); "
                            "print(d.migrations_dir())"], cwd=tmp_path, **run).stdout.split()
    assert all(Path(w).is_relative_to(venv) for w in where), where
    compiled = subprocess.run([str(py), "-c", "from worker.splat import _cpu; "
                               "from worker.localize import _nearest; "
                               "m = _cpu.compiled_compositing(); print(m.__file__ if m else "
                               "_cpu.compiled_unavailable()); p = _cpu.compiled_projection(); "
                               "print(p.__file__ if p else "
                               "_cpu.compiled_projection_unavailable()); "
                               "print(_nearest.__file__)"],
                              cwd=tmp_path, **run).stdout.split()
    assert all(Path(c).is_relative_to(venv) for c in compiled), compiled

    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("GEOLOC_")}
    env["GEOLOC_DATA_DIR"] = str(tmp_path / "data")
    log = open(tmp_path / "serve.log", "wb")  # noqa: SIM115
    proc = subprocess.Popen([str(venv / "bin" / "geoloc"), "serve", "--port", str(port)],
                            cwd=tmp_path, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline, status = time.monotonic() + 60, None
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5) as r:
                    status = r.status
                    break
            except OSError:
                time.sleep(0.3)
        assert status == 200, (tmp_path / "serve.log").read_text()[-3000:]
        assert (tmp_path / "data" / "geoloc.sqlite3").is_file()
        assert "OPEN: API keys are not required" in (tmp_path / "serve.log").read_text()
    finally:
        proc.terminate()
        proc.wait(timeout=20)
        log.close()
