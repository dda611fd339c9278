"""``geoloc index-gallery`` end to end on a tiny generated gallery, SQLite and PostgreSQL."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from service.cli import cli
from service.config import get_settings
from service.jobs.gallery import open_gallery
from tests.gallery.conftest import make_university, textured_tile, write_rgb

ROWS = ["tile_id,lat,lon,extent_m"] + [f"{i:04d},47.{i},8.5,240" for i in range(1, 7)]


def _run(*args: str) -> tuple[int, str]:
    get_settings.cache_clear()
    r = CliRunner().invoke(cli, ["index-gallery", *args])
    return r.exit_code, r.output + (str(r.exception) if r.exit_code and r.exception else "")


def _index_twice_and_search(tmp_path: Path) -> None:
    root = make_university(tmp_path / "U", 6, ROWS[:4] + ["0004,north,8.5,240"] + ROWS[5:])
    (root / "gallery_satellite" / "0003" / "0003.jpg").write_bytes(b"not a jpeg")
    code, out = _run(str(tmp_path / "U"))
    assert code == 0, out
    assert "6 tiles found; added 5, skipped 0 already indexed, failed 1" in out
    assert "0003.jpg: unreadable image" in out and "row 5 of gallery_satellite.csv" in out
    assert "1 added tiles have no geo-reference" in out  # 0004, its row was bad

    # More tiles arrive; the re-run adds only those and skips the rest.
    for tid in ("0007", "0008"):
        write_rgb(root / "gallery_satellite" / tid / f"{tid}.jpg", textured_tile(int(tid)))
    code, out = _run(str(root), "--layout", "university1652")
    assert code == 0, out
    assert "added 2, skipped 5 already indexed, failed 1" in out and "holds 7 tiles" in out
    code, out = _run(str(root))
    assert code == 0 and "added 0, skipped 7" in out

    settings = get_settings()
    g = open_gallery(settings)
    assert len(g) == 7 and g.extractor_name == "offline"
    ext = g.load_extractor()
    from worker.gallery.indexing import read_rgb

    q = ext.extract([read_rgb(g.image_path("0005"))])
    hit = g.search(q, k=3)[0][0]
    assert hit.tile_id == "0005" and hit.score == pytest.approx(1.0, abs=1e-5)
    assert hit.metadata["lat"] == pytest.approx(47.5)
    np.testing.assert_allclose(g.vectors_of(["0005"]), q, atol=1e-5)

    # A different extractor is refused with a clear message and a non-zero exit.
    code, out = _run(str(root), "--extractor", "dinov2_vits14", "--weights", str(tmp_path))
    assert code == 1 and "refusing to mix" in out


def test_cli_on_sqlite(tmp_path: Path) -> None:
    _index_twice_and_search(tmp_path)


def test_cli_on_postgresql(tmp_path: Path, pg_url: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GEOLOC_DATABASE_URL", pg_url)
    _index_twice_and_search(tmp_path)


def test_cli_bad_input_exits_non_zero(tmp_path: Path) -> None:
    code, out = _run(str(tmp_path / "nowhere"))
    assert code == 1 and "is not a directory" in out
    make_university(tmp_path / "U", 1)
    code, out = _run(str(tmp_path / "U"), "--extractor", "dinov2_vitb14")
    assert code == 1 and "dinov2_vitb14_pretrain.pth" in out
    code, out = _run(str(tmp_path / "U"), "--csv", str(tmp_path / "missing.csv"))
    assert code == 1 and "cannot read CSV" in out
