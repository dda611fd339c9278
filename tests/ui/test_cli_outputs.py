"""`geoloc localize` keeps a run folder whose printed paths exist, and writes GeoJSON."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from rfc7946 import validate_rfc7946

pytestmark = pytest.mark.slow


def test_localize_keeps_its_run_folder_and_writes_geojson(tmp_path: Path, indexed_town) -> None:  # type: ignore[no-untyped-def]
    settings, scene = indexed_town

    env = {k: v for k, v in os.environ.items() if not k.startswith("GEOLOC_")}
    env["GEOLOC_DATA_DIR"] = str(settings.data_dir)
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    geojson = tmp_path / "fix.geojson"
    run = subprocess.run(
        [sys.executable, "-m", "service.cli", "localize", str(scene), "--views", "20",
         "--iterations", "1", "--splat-iterations", "60", "--json", "--geojson", str(geojson)],
        cwd=cwd, env=env, capture_output=True, text=True, timeout=900,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout)
    work = Path(out["work_dir"])
    assert work == (cwd / "geoloc-runs" / scene.name).resolve()
    # Every path the result names exists after the command has exited.
    for it in out["iterations"]:
        assert (work / it["render_path"]).is_file()
        for tile, rel in it["match_pictures"].items():
            assert (work / rel).is_file()
            assert it["match_views"][tile]["inliers"] >= 0  # what the picture shows
    assert out["iterations"][-1]["match_pictures"]
    assert json.loads((work / "result.json").read_text())["ranking"] == out["ranking"]
    # Ranked tiles carry their geo-reference; the result says what produced it.
    assert all(t["lat"] is not None and t["extent_m"] > 0 for t in out["ranking"])
    assert out["schema_version"] == 3 and out["extractor_id"]
    assert out["options"]["views"] == 20 and out["options"]["splat_iterations"] == 60
    doc = json.loads(geojson.read_text())
    validate_rfc7946(doc)
    assert doc["features"][0]["geometry"]["coordinates"] == pytest.approx(
        [out["location"]["lon"], out["location"]["lat"]], abs=1e-8)
    assert sum(f["properties"]["kind"] == "tile" for f in doc["features"]) == min(
        10, len(out["ranking"]))
