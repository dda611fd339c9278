from __future__ import annotations

import struct
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from worker.ingest import IngestConfig, IngestError, even_subsample, ingest_images


def _img(path: Path, w: int = 40, h: int = 30, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    assert cv2.imwrite(str(path), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))


def test_skips_corrupt_and_non_images_by_name(tmp_path: Path) -> None:
    src = tmp_path / "in"
    src.mkdir()
    for k in range(3):
        _img(src / f"img{k}.jpg", seed=k)
    (src / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    (src / "notes.txt").write_text("hello")
    (src / ".DS_Store").write_bytes(b"\0")
    res = ingest_images(src, tmp_path / "job")
    assert [Path(n).name for n in res.source_names] == ["img0.jpg", "img1.jpg", "img2.jpg"]
    assert dict(res.skipped) == {
        "broken.jpg": "unreadable or corrupt image data",
        "notes.txt": "not a JPEG/PNG file",
    }
    assert all(p.is_file() and p.parent == tmp_path / "job/images" for p in res.images)
    with pytest.raises(IngestError) as e:
        ingest_images(src, tmp_path / "job2", IngestConfig(strict=True))
    assert "broken.jpg" in str(e.value) and "notes.txt" in str(e.value)
    assert {n for n, _ in e.value.bad_files} == {"broken.jpg", "notes.txt"}


def test_nothing_readable_is_an_error(tmp_path: Path) -> None:
    src = tmp_path / "in"
    src.mkdir()
    (src / "a.png").write_bytes(b"garbage")
    with pytest.raises(IngestError, match="0 readable image"):
        ingest_images(src, tmp_path / "job")
    with pytest.raises(IngestError, match="does not exist"):
        ingest_images(tmp_path / "missing", tmp_path / "job")
    (tmp_path / "x.tar").write_bytes(b"x")
    with pytest.raises(IngestError, match="neither a folder nor a .zip"):
        ingest_images(tmp_path / "x.tar", tmp_path / "job")
    (tmp_path / "bad.zip").write_bytes(b"not a zip")
    with pytest.raises(IngestError, match="not a valid zip"):
        ingest_images(tmp_path / "bad.zip", tmp_path / "job")


def test_zip_never_extracts_outside(tmp_path: Path) -> None:
    good = tmp_path / "g.jpg"
    _img(good)
    z = tmp_path / "up.zip"
    with zipfile.ZipFile(z, "w") as zf:
        zf.write(good, "scene/b.jpg")
        zf.write(good, "scene/a.jpg")
        zf.write(good, "__MACOSX/scene/._a.jpg")
    res = ingest_images(z, tmp_path / "job")
    assert res.source_names == ["scene/a.jpg", "scene/b.jpg"]
    # Hostile names: the API's validator (worker.archive) refuses the whole archive.
    for evil in ("../../evil.jpg", "/abs/evil2.jpg"):
        bad = tmp_path / "bad.zip"
        with zipfile.ZipFile(bad, "w") as zf:
            zf.write(good, "scene/a.jpg")
            zf.writestr(zipfile.ZipInfo(evil), good.read_bytes())  # write() sanitises
        with pytest.raises(IngestError, match="unsafe member path"):
            ingest_images(bad, tmp_path / "job2")
    assert not (tmp_path / "evil.jpg").exists() and not (tmp_path.parent / "evil.jpg").exists()


def test_even_subsample_and_downscale(tmp_path: Path) -> None:
    assert even_subsample(list(range(54)), 10) == [0, 6, 12, 18, 24, 29, 35, 41, 47, 53]
    assert even_subsample([1, 2], 5) == [1, 2]
    src = tmp_path / "in"
    src.mkdir()
    for k in range(12):  # natural order: image-2 before image-10
        _img(src / f"image-{k + 1}.png", w=200, h=100, seed=k)
    res = ingest_images(src, tmp_path / "job", IngestConfig(n_views=4, max_size=64))
    assert res.source_names == ["image-1.png", "image-5.png", "image-8.png", "image-12.png"]
    assert res.sizes == [(64, 32)] * 4 and res.n_valid == 12
    assert cv2.imread(str(res.images[0])).shape == (32, 64, 3)


def _with_exif_orientation(jpeg: bytes, orientation: int) -> bytes:
    # Minimal big-endian TIFF with one IFD entry: Orientation (0x0112), SHORT, count 1.
    tiff = b"MM\x00\x2a" + struct.pack(">I", 8) + struct.pack(">H", 1)
    tiff += struct.pack(">HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack(">I", 0)
    payload = b"Exif\x00\x00" + tiff
    app1 = b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload
    return jpeg[:2] + app1 + jpeg[2:]


def test_exif_orientation_is_applied(tmp_path: Path) -> None:
    ok, buf = cv2.imencode(".jpg", np.full((20, 40, 3), 128, np.uint8))
    assert ok
    src = tmp_path / "in"
    src.mkdir()
    (src / "rot.jpg").write_bytes(_with_exif_orientation(buf.tobytes(), 6))  # 90 deg CW
    res = ingest_images(src, tmp_path / "job")
    assert res.sizes == [(20, 40)]
