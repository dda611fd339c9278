"""The zip validator against hostile and broken uploads, directly and property-based."""

from __future__ import annotations

import io
import stat
import zipfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from svc_helpers import good_zip, image_bytes, make_zip

from service.uploads import UploadError, UploadLimits, extract_images, receive_upload

LIMITS = UploadLimits(max_bytes=10 << 20, max_unzipped_bytes=20 << 20, max_members=50)


def _receive(tmp_path: Path, data: bytes, limits: UploadLimits = LIMITS):
    return receive_upload(io.BytesIO(data), tmp_path / "jobs" / "j1", limits)


def _files_under(root: Path) -> set[Path]:
    return {p for p in root.rglob("*")} if root.exists() else set()


def test_good_zip_extracts_images_and_lists_the_rest(tmp_path: Path) -> None:
    data = make_zip({**{f"a/img{i}.jpg": image_bytes(seed=i) for i in range(3)},
                     "b/x.png": image_bytes(".png"), "readme.txt": b"hello",
                     "__MACOSX/._img0.jpg": b"junk", "dir/": b""})
    report = _receive(tmp_path, data)
    images = sorted(p.name for p in (tmp_path / "jobs/j1/images").iterdir())
    assert images == sorted(report.images) == ["img0.jpg", "img1.jpg", "img2.jpg", "x.png"]
    assert any(r.startswith("readme.txt: not an image") for r in report.ignored)
    assert not (tmp_path / "jobs/j1/upload.zip").exists()


def test_duplicate_basenames_do_not_overwrite(tmp_path: Path) -> None:
    data = make_zip({f"d{i}/same.jpg": image_bytes(seed=i) for i in range(3)})
    report = _receive(tmp_path, data)
    assert len(set(report.images)) == 3


@pytest.mark.parametrize("name, why", [
    ("../evil.jpg", "'..'"), ("a/../../evil.jpg", "'..'"), ("/etc/evil.jpg", "absolute"),
    ("C:/evil.jpg", "absolute"), ("a\\..\\evil.jpg", "backslash"),
])
def test_hostile_paths_are_refused_and_nothing_is_left(tmp_path: Path, name: str, why: str) -> None:
    data = make_zip({name: image_bytes(), **{f"ok{i}.jpg": image_bytes(seed=i) for i in range(3)}})
    with pytest.raises(UploadError) as err:
        _receive(tmp_path, data)
    assert err.value.status == 422 and why in err.value.message
    assert _files_under(tmp_path) == {tmp_path / "jobs"}  # job dir removed, nothing outside


def test_symlink_member_is_refused(tmp_path: Path) -> None:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for i in range(3):
            zf.writestr(f"ok{i}.jpg", image_bytes(seed=i))
        link = zipfile.ZipInfo("link.jpg")
        link.external_attr = (stat.S_IFLNK | 0o777) << 16
        zf.writestr(link, "/etc/passwd")
    with pytest.raises(UploadError, match="symbolic link") as err:
        _receive(tmp_path, buf.getvalue())
    assert err.value.status == 422
    assert not (tmp_path / "jobs/j1").exists()


def test_zip_bomb_ratio_is_refused(tmp_path: Path) -> None:
    bomb = make_zip({"bomb.jpg": b"\xff\xd8\xff" + b"\0" * (8 << 20),
                     **{f"ok{i}.jpg": image_bytes(seed=i) for i in range(3)}},
                    zipfile.ZIP_DEFLATED)
    with pytest.raises(UploadError, match="zip bomb") as err:
        _receive(tmp_path, bomb)
    assert err.value.status == 413
    assert not (tmp_path / "jobs/j1").exists()


def test_total_uncompressed_cap(tmp_path: Path) -> None:
    small = UploadLimits(max_bytes=10 << 20, max_unzipped_bytes=100_000, max_members=50)
    data = make_zip({f"img{i}.png": image_bytes(".png", seed=i, size=128) for i in range(4)})
    with pytest.raises(UploadError, match="inflate") as err:
        _receive(tmp_path, data, small)
    assert err.value.status == 413


def test_forged_sizes_are_refused(tmp_path: Path) -> None:
    data = bytearray(make_zip({f"img{i}.png": image_bytes(".png", seed=i, size=128)
                               for i in range(4)}))
    # Claim 1 byte per member in the central directory, so the declared total passes the cap.
    pos = data.find(b"PK\x01\x02")
    while pos != -1:
        data[pos + 24:pos + 28] = (1).to_bytes(4, "little")
        pos = data.find(b"PK\x01\x02", pos + 4)
    small = UploadLimits(max_bytes=10 << 20, max_unzipped_bytes=100_000, max_members=50)
    with pytest.raises(UploadError) as err:
        _receive(tmp_path, bytes(data), small)
    assert err.value.status in (413, 422)
    assert not (tmp_path / "jobs/j1").exists()


def test_member_count_cap(tmp_path: Path) -> None:
    data = make_zip({f"f{i}.txt": b"x" for i in range(51)})
    with pytest.raises(UploadError, match="members") as err:
        _receive(tmp_path, data)
    assert err.value.status == 413


def test_corrupt_and_truncated_images_are_skipped_with_reason(tmp_path: Path) -> None:
    jpg = image_bytes(seed=9)
    data = make_zip({**{f"ok{i}.jpg": image_bytes(seed=i) for i in range(3)},
                     "garbage.jpg": b"\xff\xd8\xff" + b"\x13" * 500, "trunc.jpg": jpg[:200],
                     "text.png": b"not a png at all", "empty.jpg": b""})
    report = _receive(tmp_path, data)
    assert len(report.images) == 3
    reasons = dict(r.split(": ", 1) for r in report.ignored)
    assert set(reasons) == {"garbage.jpg", "trunc.jpg", "text.png", "empty.jpg"}
    assert "not a JPEG or PNG" in reasons["text.png"]


def test_fewer_than_three_usable_images(tmp_path: Path) -> None:
    data = make_zip({"a.jpg": image_bytes(), "b.jpg": image_bytes(seed=1), "c.txt": b"x"})
    with pytest.raises(UploadError, match="at least 3 usable images, found 2") as err:
        _receive(tmp_path, data)
    assert err.value.status == 422
    assert not (tmp_path / "jobs/j1").exists()


def test_member_header_outside_the_archive_is_the_clients_error(tmp_path: Path) -> None:
    # Found by the property test below: the central directory puts a.jpg's local header at
    # offset -1 once zipfile corrects for the (forged) directory position.
    data = (b"PK\x03\x04\x14\x00\x00\x00\x00\x00\x8d4\x92]\xa5\x8f\xec\x1c\x07\x00\x00\x00"
            b"\x07\x00\x00\x00\x05\x00\x00\x00a.jpg\xff\xd8\xffjunkPK\x01\x02\x14\x03\x14\x00"
            b"\x00\x00\x00\x00\x8d4\x92]\xa5\x8f\xec\x1c\x07\x00\x00\x00\x07\x00\x00\x00\x05"
            b"\x00\x00\x00\x00\x00\x00\x00\x00\x00\x00\x00\x80\x01\x00\x00\x00\x00a.jpgPK"
            b"\x05\x06\x00\x00\x00\x00\x01\x00\x01\x003\x00\x00\x00+\x00\x00\x00\x00\x00")
    (tmp_path / "z.zip").write_bytes(data)
    with pytest.raises(UploadError, match="outside the archive") as err:
        extract_images(tmp_path / "z.zip", tmp_path / "job" / "images", LIMITS)
    assert err.value.status == 422 and not (tmp_path / "job").exists()


def test_not_a_zip(tmp_path: Path) -> None:
    with pytest.raises(UploadError, match="not a zip") as err:
        _receive(tmp_path, image_bytes())
    assert err.value.status == 415


def test_oversize_upload_stops_streaming(tmp_path: Path) -> None:
    small = UploadLimits(max_bytes=1000, max_unzipped_bytes=1 << 20, max_members=50)
    with pytest.raises(UploadError, match="exceeds") as err:
        _receive(tmp_path, good_zip(), small)
    assert err.value.status == 413
    assert not (tmp_path / "jobs/j1").exists()


# --- property-based: whatever the bytes, only UploadError, and nothing outside the target ---

_names = st.sampled_from(["a.jpg", "../x.jpg", "/abs.jpg", "d/b.png", "c.txt", "..", "./e.jpg",
                          "dir/", "f.JPEG", "g\\h.jpg", "x/../../y.png", "\u00e9t\u00e9.jpg"])


@st.composite
def zips(draw: st.DrawFn) -> bytes:
    members = draw(st.lists(st.tuples(_names, st.sampled_from([
        image_bytes(seed=1), image_bytes(".png", seed=2), b"", b"\xff\xd8\xffjunk", b"text"])),
        max_size=6))
    method = draw(st.sampled_from([zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED]))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", method) as zf:
        for name, data in members:
            zf.writestr(name, data)
    raw = bytearray(buf.getvalue())
    for _ in range(draw(st.integers(0, 4))):  # flip some bytes: corrupt headers, data, CRCs
        if raw:
            i = draw(st.integers(0, len(raw) - 1))
            raw[i] = draw(st.integers(0, 255))
    if draw(st.booleans()):
        raw = raw[: draw(st.integers(0, len(raw)))]
    return bytes(raw)


@pytest.mark.filterwarnings("ignore:Duplicate name")
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                   HealthCheck.function_scoped_fixture])
@given(data=zips())
def test_validator_never_escapes_and_raises_only_its_error(tmp_path: Path, data: bytes) -> None:
    import shutil
    import uuid

    root = tmp_path / uuid.uuid4().hex
    (root / "outside").mkdir(parents=True)
    (root / "z.zip").write_bytes(data)
    target = root / "job" / "images"
    try:
        report = extract_images(root / "z.zip", target, LIMITS)
    except UploadError as exc:
        assert exc.status in (413, 415, 422)
    else:
        assert len(report.images) >= 3
        assert sorted(p.name for p in target.iterdir()) == sorted(report.images)
    for p in root.rglob("*"):
        assert p.is_relative_to(target) or p in {root / "outside", root / "z.zip", root / "job",
                                                  target}, p
        assert not p.is_symlink()
    assert not any((root / "outside").iterdir())
    shutil.rmtree(root)
