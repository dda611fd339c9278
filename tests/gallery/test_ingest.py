from __future__ import annotations

from pathlib import Path

import pytest

from tests.gallery.conftest import make_university, textured_tile, write_rgb
from worker.gallery.ingest import GalleryInputError, detect_layout, scan_gallery


def test_layouts_are_detected(tmp_path: Path) -> None:
    test = make_university(tmp_path / "U", 2)
    assert detect_layout(tmp_path / "U") == ("university1652", test)  # dataset top folder
    assert detect_layout(test) == ("university1652", test)
    sues = tmp_path / "S"
    write_rgb(sues / "satellite-view" / "0007" / "0.png", textured_tile(7))
    assert detect_layout(sues) == ("sues200", sues)
    plain = tmp_path / "P"
    write_rgb(plain / "a.png", textured_tile(1))
    assert detect_layout(plain) == ("folder", plain)
    scan = scan_gallery(sues)
    assert [(t.tile_id, t.path.name, t.lat) for t in scan.tiles] == [("0007", "0.png", None)]
    assert scan.without_geo == 1


def test_csv_is_found_and_bad_rows_are_reported(tmp_path: Path) -> None:
    rows = [
        "tile_id,lat,lon,extent_m,rotation",
        "0001,47.1,8.5,240,0",
        "0002,95.0,8.5,240,",  # lat out of range
        "0003,abc,8.5,240,",  # not a number
        "0002,47.2,8.6,240,",  # valid row for 0002 after the bad one
        ",47.2,8.6,240,",  # empty id
        "0003,47.3,,240,",  # lat without lon
        "0009,47.3,8.7,240,",  # no such image
        "0004,47.4,8.8,-5,",  # negative extent
    ]
    test = make_university(tmp_path / "U", 4, rows)
    scan = scan_gallery(test)
    assert scan.csv_path == test / "gallery_satellite.csv"
    by_id = {t.tile_id: t for t in scan.tiles}
    assert len(by_id) == 4  # every image is still a tile; bad rows only lose geo-reference
    assert (by_id["0001"].lat, by_id["0001"].lon, by_id["0001"].extent_m) == (47.1, 8.5, 240.0)
    assert by_id["0001"].rotation == 0.0 and by_id["0002"].lat == 47.2
    assert by_id["0003"].lat is None and by_id["0004"].lat is None
    text = "\n".join(map(str, scan.issues))
    for n in (3, 4, 6, 7, 9):
        assert f"row {n} of gallery_satellite.csv" in text
    assert "lat=95.0" in text and "'abc' is not a number" in text and "empty tile_id" in text
    assert "'0009' listed but has no image" in text
    assert "row 5 " not in text and "row 2 " not in text


def test_folder_with_explicit_csv(tmp_path: Path) -> None:
    for name in ("t1", "t2"):
        write_rgb(tmp_path / "tiles" / f"{name}.jpg", textured_tile(3))
    (tmp_path / "tiles" / "notes.txt").write_text("not an image")
    csv = tmp_path / "geo.csv"
    csv.write_text("tile_id,lat,lon,extent_m\nt1,1.5,2.5,100\n")
    scan = scan_gallery(tmp_path / "tiles", "folder", csv)
    assert [(t.tile_id, t.lat) for t in scan.tiles] == [("t1", 1.5), ("t2", None)]


def test_unusable_input_is_fatal_with_a_message(tmp_path: Path) -> None:
    with pytest.raises(GalleryInputError, match="is not a directory"):
        scan_gallery(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(GalleryInputError, match="no tile images"):
        scan_gallery(tmp_path / "empty")
    test = make_university(tmp_path / "U", 1, ["id,latitude,longitude", "0001,1,2"])
    with pytest.raises(GalleryInputError, match="lacks column"):
        scan_gallery(test)
    with pytest.raises(GalleryInputError, match="no satellite-view/ folder"):
        scan_gallery(test, "sues200")
