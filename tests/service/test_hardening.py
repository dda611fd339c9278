"""The attacks of issue 14, each refused with a 4xx and a reason (or made harmless)."""

from __future__ import annotations

import io
import json
import socket
import struct
import threading
import time
import zipfile
import zlib
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from hypothesis import given
from hypothesis import strategies as st
from svc_helpers import good_zip, image_bytes, make_zip

from service.config import Settings
from service.uploads import UploadError, UploadLimits, extract_images, receive_upload
from worker.archive import (
    DEFAULT_LIMITS,
    ArchiveLimits,
    image_size,
    out_name,
    read_central_directory_bounds,
)

LIMITS = UploadLimits(max_bytes=10 << 20, max_unzipped_bytes=20 << 20, max_members=50)


def _post(client: TestClient, data: bytes, options: str | None = None, **kw):  # type: ignore[no-untyped-def]
    form = {"options": options} if options is not None else {}
    return client.post("/jobs", files={"file": ("scene.zip", data, "application/zip")},
                       data=form, **kw)


def _fake_jpeg(size: int) -> bytes:
    return b"\xff\xd8\xff" + b"\0" * size


# --- archive caps --------------------------------------------------------------------------


def test_many_members_under_the_ratio_floor_cannot_inflate_the_archive(tmp_path: Path) -> None:
    """15 members just under 1 MiB of zeros each: every one skips the per-member ratio check,
    the archive-wide bound refuses them before anything is written."""
    members = {f"m{i:03d}.jpg": _fake_jpeg((1 << 20) - 4096) for i in range(15)}
    members.update({f"ok{i}.jpg": image_bytes(seed=i) for i in range(3)})
    data = make_zip(members, zipfile.ZIP_DEFLATED)
    assert len(data) < 200_000  # ~15 MB of images in a small archive
    with pytest.raises(UploadError, match="zip bomb") as err:
        receive_upload(io.BytesIO(data), tmp_path / "j", LIMITS)
    assert err.value.status == 413
    assert not (tmp_path / "j").exists()


def test_inflation_is_bounded_even_when_sizes_are_forged(tmp_path: Path) -> None:
    data = bytearray(make_zip({f"m{i}.jpg": _fake_jpeg(900_000) for i in range(12)},
                              zipfile.ZIP_DEFLATED))
    pos = data.find(b"PK\x01\x02")
    while pos != -1:  # declare 1 byte per member in the central directory
        data[pos + 24:pos + 28] = (1).to_bytes(4, "little")
        pos = data.find(b"PK\x01\x02", pos + 4)
    (tmp_path / "z.zip").write_bytes(bytes(data))
    with pytest.raises(UploadError) as err:
        extract_images(tmp_path / "z.zip", tmp_path / "out", LIMITS)
    assert err.value.status in (413, 422)
    written = sum(p.stat().st_size for p in (tmp_path / "out").rglob("*")) if (
        tmp_path / "out").exists() else 0
    assert written <= 8 << 20


def _many_members_zip(n: int) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for i in range(n):
            zf.writestr(f"f{i}", b"")
    return buf.getvalue()


def test_member_count_is_read_before_the_central_directory_is_parsed(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "z.zip").write_bytes(_many_members_zip(5000))
    opened: list[object] = []
    real = zipfile.ZipFile.__init__

    def spy(self, *a, **kw):  # type: ignore[no-untyped-def]
        opened.append(a)
        real(self, *a, **kw)

    monkeypatch.setattr(zipfile.ZipFile, "__init__", spy)
    with pytest.raises(UploadError, match="5000 members") as err:
        extract_images(tmp_path / "z.zip", tmp_path / "out", LIMITS)
    assert err.value.status == 413 and not opened


def test_a_lying_member_count_is_caught_by_the_directory_size(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    data = bytearray(_many_members_zip(3000))
    eocd = data.rfind(b"PK\x05\x06")
    data[eocd + 8:eocd + 12] = struct.pack("<HH", 3, 3)  # "3 entries"
    (tmp_path / "z.zip").write_bytes(bytes(data))
    monkeypatch.setattr(zipfile.ZipFile, "__init__",
                        lambda *a, **k: pytest.fail("central directory parsed"))
    with pytest.raises(UploadError, match="central directory") as err:
        extract_images(tmp_path / "z.zip", tmp_path / "out", LIMITS)
    assert err.value.status == 413


def test_zip64_end_record_is_read(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(zipfile, "ZIP_FILECOUNT_LIMIT", 2)  # forces the Zip64 end records
    data = _many_members_zip(7)
    assert b"PK\x06\x06" in data
    entries, cd_size = read_central_directory_bounds(io.BytesIO(data), len(data))
    assert entries == 7 and cd_size > 7 * 46


# --- image headers -------------------------------------------------------------------------


def _png_header_only(w: int, h: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr
    chunk += struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    idat = zlib.compress(b"\0" * 1000)
    chunk += struct.pack(">I", len(idat)) + b"IDAT" + idat + struct.pack(
        ">I", zlib.crc32(b"IDAT" + idat))
    return b"\x89PNG\r\n\x1a\n" + chunk + b"\0\0\0\0IEND\xaeB`\x82"


def test_image_size_from_headers(tmp_path: Path) -> None:
    jpg = image_bytes(".jpg", size=96)
    app1 = b"Exif\0\0" + bytes(range(256)) * 40  # a big APP1 segment before the frame header
    with_exif = jpg[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + jpg[2:]
    for name, data, want in [("a.jpg", jpg, ("jpeg", 96, 96)),
                             ("b.jpg", with_exif, ("jpeg", 96, 96)),
                             ("c.png", image_bytes(".png", size=40), ("png", 40, 40)),
                             ("d.png", _png_header_only(20000, 20000), ("png", 20000, 20000)),
                             ("e.jpg", b"\xff\xd8\xff\xd9", None), ("f.png", b"\x89PNG", None)]:
        (tmp_path / name).write_bytes(data)
        assert image_size(tmp_path / name) == want, name


def test_huge_declared_image_is_skipped_before_any_decode(tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    import cv2

    decoded: list[int] = []
    real = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda buf, flags: decoded.append(len(buf)) or real(
        buf, flags))
    data = make_zip({"huge.png": _png_header_only(20000, 20000),
                     **{f"ok{i}.jpg": image_bytes(seed=i) for i in range(3)}})
    report = receive_upload(io.BytesIO(data), tmp_path / "j", LIMITS)
    assert len(report.images) == 3
    assert any(r.startswith("huge.png: header declares 20000x20000") for r in report.ignored)
    assert len(decoded) == 3  # only the good ones were decoded
    assert not (tmp_path / "j/images/huge.png").exists()


def test_pixel_cap_is_a_limit(tmp_path: Path) -> None:
    small = UploadLimits(10 << 20, 20 << 20, 50, max_image_pixels=64 * 64 - 1)
    data = make_zip({f"ok{i}.jpg": image_bytes(seed=i, size=64) for i in range(3)})
    with pytest.raises(UploadError, match="more than the limit of 4095"):
        receive_upload(io.BytesIO(data), tmp_path / "j", small)


# --- names -----------------------------------------------------------------------------------


def test_generated_names_never_collide(tmp_path: Path) -> None:
    names = ["a.jpg", "0002_a.jpg", "sub/a.jpg", "A.JPG", "a_2.jpg", "sub2/a_2.jpg", "x/a.jpg"]
    data = make_zip({n: image_bytes(seed=i) for i, n in enumerate(names)})
    report = receive_upload(io.BytesIO(data), tmp_path / "j", LIMITS)
    assert len(report.images) == len(names) == len({n.lower() for n in report.images})
    assert report.members == names


@given(st.lists(st.text(alphabet="aA_.2/é0", min_size=1, max_size=12), max_size=30))
def test_out_name_is_unique_for_any_names(members: list[str]) -> None:
    used: set[str] = set()
    out = [out_name(m, used) for m in members]
    assert len({o.lower() for o in out}) == len(out)
    assert all("/" not in o and not o.startswith(".") and len(o) <= 120 for o in out)


# --- the CLI's ingest uses the same validator ---------------------------------------------


def test_cli_ingest_refuses_the_bomb_the_api_refuses(tmp_path: Path) -> None:
    from worker.ingest import IngestError, ingest_images

    members = {f"m{i:03d}.jpg": _fake_jpeg((1 << 20) - 4096) for i in range(15)}
    members.update({f"ok{i}.jpg": image_bytes(seed=i) for i in range(3)})
    (tmp_path / "z.zip").write_bytes(make_zip(members, zipfile.ZIP_DEFLATED))
    with pytest.raises(IngestError, match="zip bomb"):
        ingest_images(tmp_path / "z.zip", tmp_path / "work")
    assert ArchiveLimits(1 << 30, 4 << 30, 1000) == DEFAULT_LIMITS
    assert Settings().upload_max_image_pixels == DEFAULT_LIMITS.max_image_pixels


# --- API --------------------------------------------------------------------------------------



@pytest.mark.services
def test_every_413_has_one_shape(tmp_path: Path, queue_name: str) -> None:
    from service.api.deps import TaskQueue
    from service.api.main import create_app
    from service.db import upgrade_database
    from service.jobs.celery_app import make_celery

    s = Settings(data_dir=tmp_path / "data", upload_max_bytes=200_000,
                 upload_max_unzipped_bytes=50_000)
    upgrade_database(s.resolved_database_url)
    with TestClient(create_app(s, TaskQueue(make_celery(s, queue=queue_name)))) as c:
        big = make_zip({f"img{i}.jpg": image_bytes(seed=i, size=256) for i in range(12)})
        responses = {
            "content-length": c.post("/jobs", content=b"x" * 2_000_000,
                                     headers={"content-type": "multipart/form-data; boundary=b"}),
            "streamed": c.post("/jobs", content=iter([b"x" * 600_000] * 4),
                               headers={"content-type": "multipart/form-data; boundary=b"}),
            "file part": _post(c, big + b"\0" * 50_000),
            "inflated": _post(c, make_zip({f"img{i}.png": image_bytes(".png", seed=i, size=128)
                                           for i in range(4)})),
            "json body": c.post("/evaluations", content=b"{" + b" " * 1_100_000 + b"}",
                                headers={"content-type": "application/json"}),
        }
        for what, r in responses.items():
            assert r.status_code == 413, (what, r.text)
            assert r.headers["content-type"] == "application/json", what
            body = r.json()
            assert set(body) == {"detail"} and isinstance(body["detail"], str), what
            assert "limit" in body["detail"], what
        assert c.get("/jobs").json()["total"] == 0
        assert not any(s.jobs_dir.iterdir())


@pytest.mark.services
def test_integer_path_and_query_bounds_are_422(client: TestClient) -> None:
    job_id = _post(client, good_zip()).json()["id"]
    for url in (f"/jobs/{job_id}/renders/{10**20}", f"/jobs/{job_id}/renders/-1",
                f"/jobs?offset={10**20}", "/jobs?limit=100000000000000000000",
                f"/jobs/{'x' * 5000}", f"/evaluations/{'x' * 5000}"):
        r = client.get(url, headers={"Authorization": "Bearer s3cret"})
        assert r.status_code == 422, (url, r.text)
    assert client.get(f"/jobs?offset={10**9}").json()["data"] == []


@pytest.mark.services
@pytest.mark.parametrize("options, why", [
    ("[" * 1000 + "]" * 1000, "nested"),
    ('{"prior": {"lat": 1, "lon": 2, "radius_m": Infinity}}', "Infinity"),
    ('{"views": NaN}', "NaN"),
    ('{"a": "' + "[" * 5000 + '"}', "typo"),  # brackets inside a string do not count
])
def test_hostile_options_are_422(client: TestClient, settings: Settings, options: str,
                                 why: str) -> None:
    r = _post(client, good_zip(), options)
    assert r.status_code == 422, r.text
    assert "invalid options" in r.json()["detail"]
    if why != "typo":
        assert why in r.json()["detail"]
    assert client.get("/jobs").json()["total"] == 0
    assert not any(settings.jobs_dir.iterdir())


@pytest.mark.services
def test_colliding_names_are_accepted_and_no_error_names_a_server_path(
        client: TestClient, settings: Settings) -> None:
    data = make_zip({n: image_bytes(seed=i) for i, n in
                     enumerate(["a.jpg", "0002_a.jpg", "sub/a.jpg"])})
    r = _post(client, data)
    assert r.status_code == 202, r.text
    assert r.json()["images"] == 3
    bad = _post(client, make_zip({"a.jpg": image_bytes(), "b.jpg": b"\xff\xd8\xffjunk"}))
    assert bad.status_code == 422 and str(settings.data_dir.resolve()) not in bad.text
    assert str(settings.data_dir) not in bad.text


@pytest.mark.services
def test_cancelling_a_job_removes_its_files(client: TestClient, settings: Settings) -> None:
    job_id = _post(client, good_zip()).json()["id"]
    assert (settings.jobs_dir / job_id / "images").is_dir()
    assert client.delete(f"/jobs/{job_id}").status_code == 204
    assert client.get(f"/jobs/{job_id}").json()["state"] == "cancelled"
    assert not (settings.jobs_dir / job_id).exists()


@pytest.mark.services
def test_response_urls_do_not_follow_a_forged_host(tmp_path: Path, queue_name: str) -> None:
    from service.api.deps import TaskQueue
    from service.api.main import create_app
    from service.db import upgrade_database
    from service.jobs.celery_app import make_celery

    def status_url(settings: Settings, host: str) -> str:
        upgrade_database(settings.resolved_database_url)
        app = create_app(settings, TaskQueue(make_celery(settings, queue=queue_name)))
        with TestClient(app) as c:
            r = _post(c, good_zip(), headers={"host": host})
            assert r.status_code == 202, r.text
            return r.json()["status_url"]

    data = tmp_path / "data"
    evil = status_url(Settings(data_dir=data), "evil.example")
    assert "evil" not in evil and evil.startswith("/jobs/")
    assert status_url(Settings(data_dir=data), "localhost:8000").startswith(
        "http://localhost:8000/jobs/")
    assert status_url(Settings(data_dir=data, allowed_hosts=["geo.example"]),
                      "geo.example").startswith("http://geo.example/jobs/")
    fixed = status_url(Settings(data_dir=data, public_base_url="https://api.example/v1/"),
                       "evil.example")
    assert fixed.startswith("https://api.example/v1/jobs/")


def test_body_is_streamed_into_the_job_folder(tmp_path: Path, queue_name: str,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """A real server on loopback gets half a body: its bytes are already in the job folder,
    and nothing was spooled to the system temp dir."""
    import tempfile

    import uvicorn

    from service.api.deps import TaskQueue
    from service.api.main import create_app
    from service.db import upgrade_database
    from service.jobs.celery_app import make_celery

    systmp = tmp_path / "systmp"
    systmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(systmp))
    s = Settings(data_dir=tmp_path / "data")
    upgrade_database(s.resolved_database_url)
    s.jobs_dir.mkdir(parents=True)
    app = create_app(s, TaskQueue(make_celery(s, queue=queue_name)))
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 20
        while not server.started and time.monotonic() < deadline:
            time.sleep(0.05)
        zip_bytes = make_zip({f"v{i}.png": image_bytes(".png", seed=i, size=700)
                              for i in range(4)})
        assert len(zip_bytes) > 4 << 20
        head = (b'--BB\r\nContent-Disposition: form-data; name="file"; filename="s.zip"\r\n'
                b"Content-Type: application/zip\r\n\r\n")
        body = head + zip_bytes + b'\r\n--BB\r\nContent-Disposition: form-data; name="options"'
        body += b"\r\n\r\n{}\r\n--BB--\r\n"
        conn = socket.create_connection(("127.0.0.1", port))
        conn.sendall(b"POST /jobs HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                     b"Content-Type: multipart/form-data; boundary=BB\r\n"
                     + f"Content-Length: {len(body)}\r\n\r\n".encode())
        half = len(body) // 2
        conn.sendall(body[:half])
        deadline, partial = time.monotonic() + 20, []
        while time.monotonic() < deadline:
            partial = [p for p in s.jobs_dir.glob("*/upload.zip") if p.stat().st_size > 1 << 20]
            if partial:
                break
            time.sleep(0.05)
        assert partial, "no part of the upload reached the job folder while it streamed"
        assert not any(systmp.iterdir())
        conn.sendall(body[half:])
        reply = b""
        while b"\r\n\r\n" not in reply or not reply.rstrip().endswith(b"}"):
            chunk = conn.recv(65536)
            if not chunk:
                break
            reply += chunk
        conn.close()
        assert reply.startswith(b"HTTP/1.1 202"), reply[:500]
        job = json.loads(reply.split(b"\r\n\r\n", 1)[1])
        assert job["images"] == 4
        assert not (s.jobs_dir / job["id"] / "upload.zip").exists()
        assert not any(systmp.iterdir())
    finally:
        server.should_exit = True
        thread.join(timeout=10)


# --- evaluations ------------------------------------------------------------------------------


def test_malformed_ground_truth_fails_the_evaluation_with_a_reason(tmp_path: Path) -> None:
    from service.crud import evaluations as eval_crud
    from service.db import session_scope, upgrade_database
    from service.jobs.runner import plan_evaluation

    s = Settings(data_dir=tmp_path / "data")
    upgrade_database(s.resolved_database_url)
    root = tmp_path / "ds"
    (root / "query_drone" / "0001").mkdir(parents=True)
    (root / "gallery_satellite" / "0001").mkdir(parents=True)
    (root / "query_drone" / "0001" / "a.jpg").write_bytes(image_bytes())
    (root / "ground_truth.json").write_text('{"scenes": {"0001": ')
    with session_scope(s.resolved_database_url) as sess:
        ev, _ = eval_crud.get_or_create_evaluation(session=sess, dataset_path=str(root),
                                                   layout="university1652", options={})
        ev_id = ev.id
    assert plan_evaluation(ev_id, s) == []
    with session_scope(s.resolved_database_url) as sess:
        ev = eval_crud.get_evaluation(session=sess, evaluation_id=ev_id)
        assert ev is not None and ev.state == "failed"
        assert "ground_truth.json is not valid JSON" in (ev.error or "")
