"""Receiving a job's zip of drone images: stream it to disk, check it, extract only the images.

Everything is written inside the job's own directory, through names this module makes itself
(never a path taken from the archive), so zip-slip, absolute paths and symlinks cannot escape it.
Every problem is an :class:`UploadError` carrying the HTTP status the API answers with.
"""

from __future__ import annotations

import os
import re
import shutil
import stat
import zipfile
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import BinaryIO

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
MIN_IMAGES = 3  # SfM needs at least three views
# JPEG and PNG hardly compress further: a member inflating more than this is a bomb, not a photo.
MAX_MEMBER_RATIO = 100
RATIO_FLOOR_BYTES = 1 << 20  # tiny members (thumbnails, text) may compress well legitimately
CHUNK = 1 << 20


class UploadError(Exception):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


@dataclass(frozen=True)
class UploadLimits:
    max_bytes: int
    max_unzipped_bytes: int
    max_members: int


@dataclass
class UploadReport:
    images: list[str] = field(default_factory=list)  # file names under images_dir, in zip order
    ignored: list[str] = field(default_factory=list)  # "member: reason"


def save_stream(src: BinaryIO, dest: Path, max_bytes: int) -> int:
    """Copy ``src`` to ``dest`` in chunks, stopping as soon as it exceeds ``max_bytes``."""
    total = 0
    with open(dest, "xb") as out:
        while chunk := src.read(CHUNK):
            total += len(chunk)
            if total > max_bytes:
                raise UploadError(413, f"upload exceeds the limit of {max_bytes} bytes")
            out.write(chunk)
    return total


def _safe_member_name(name: str) -> str:
    """Reject names that would escape the target if a naive extractor used them."""
    if "\x00" in name or "\\" in name:
        raise UploadError(422, f"unsafe member path {name!r}: backslash or NUL in name")
    path = PurePosixPath(name)
    if path.is_absolute() or re.match(r"^[A-Za-z]:", name):
        raise UploadError(422, f"unsafe member path {name!r}: absolute path")
    if ".." in path.parts:
        raise UploadError(422, f"unsafe member path {name!r}: '..' component")
    return name


def _image_kind(head: bytes) -> str | None:
    if head.startswith(b"\xff\xd8\xff"):
        return "jpeg"
    if head.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    return None


def _check_image(path: Path, kind: str) -> str | None:
    """Why the file is not a decodable image, or None. Decoding is the only honest check."""
    import cv2
    import numpy as np

    data = np.fromfile(path, dtype=np.uint8)
    if kind == "jpeg" and b"\xff\xd9" not in data[-1024:].tobytes():
        return "truncated JPEG (no end-of-image marker)"
    # Reduced decoding is ~8x cheaper for JPEG and still fails on corrupt data.
    flags = cv2.IMREAD_REDUCED_GRAYSCALE_8 if kind == "jpeg" else cv2.IMREAD_GRAYSCALE
    try:
        img = cv2.imdecode(data, flags)
    except cv2.error as exc:
        return f"cannot decode image: {exc}"
    if img is None or img.size == 0:
        return "cannot decode image"
    return None


def _out_name(member: str, index: int, used: set[str]) -> str:
    base = re.sub(r"[^A-Za-z0-9._-]", "_", PurePosixPath(member).name).lstrip(".") or "image"
    name = base if base.lower() not in used else f"{index:04d}_{base}"
    used.add(name.lower())
    return name


def extract_images(zip_path: Path, images_dir: Path, limits: UploadLimits) -> UploadReport:
    """Extract the usable images of ``zip_path`` into ``images_dir`` (created, must not exist).

    Raises UploadError for an unreadable/hostile archive or fewer than MIN_IMAGES images; the
    caller removes the job directory then. Never raises anything else.
    """
    try:
        return _extract(zip_path, images_dir, limits)
    except UploadError:
        raise
    except Exception as exc:
        # zipfile reports corrupt data as BadZipFile, EOFError, zlib/lzma/bz2 errors, ValueError,
        # NotImplementedError (unknown method) ... none of them is the client's business.
        raise UploadError(422, f"corrupt zip archive: {type(exc).__name__}: {exc}") from exc


def _extract(zip_path: Path, images_dir: Path, limits: UploadLimits) -> UploadReport:
    if not zipfile.is_zipfile(zip_path):
        raise UploadError(415, "the upload is not a zip archive")
    report = UploadReport()
    with zipfile.ZipFile(zip_path) as zf:
        members = zf.infolist()
        if len(members) > limits.max_members:
            raise UploadError(
                413, f"zip has {len(members)} members, more than the limit of {limits.max_members}"
            )
        declared = sum(m.file_size for m in members)
        if declared > limits.max_unzipped_bytes:
            raise UploadError(413, f"zip would inflate to {declared} bytes, more than the "
                                   f"limit of {limits.max_unzipped_bytes}")
        for m in members:  # vet every name before writing anything
            _safe_member_name(m.filename)
            if stat.S_ISLNK(m.external_attr >> 16):
                raise UploadError(422, f"zip member {m.filename!r} is a symbolic link")

        images_dir.mkdir(parents=True)
        used: set[str] = set()
        written_total = 0
        for index, m in enumerate(members):
            if m.is_dir():
                continue
            name = m.filename
            if not name.lower().endswith(IMAGE_SUFFIXES) or PurePosixPath(name).name.startswith(
                "."
            ) or name.startswith("__MACOSX/"):
                report.ignored.append(f"{name}: not an image")
                continue
            if m.flag_bits & 0x1:
                raise UploadError(422, f"zip member {name!r} is encrypted")
            out = images_dir / _out_name(name, index, used)
            # O_EXCL|O_NOFOLLOW: never follow or overwrite anything already in the directory.
            fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
            written = 0
            with os.fdopen(fd, "wb") as dst, zf.open(m) as src:
                while chunk := src.read(CHUNK):
                    written += len(chunk)
                    written_total += len(chunk)
                    # The header's sizes may lie: count what actually inflates.
                    if written_total > limits.max_unzipped_bytes:
                        raise UploadError(413, "zip inflates beyond the limit of "
                                               f"{limits.max_unzipped_bytes} bytes")
                    if written > RATIO_FLOOR_BYTES and written > MAX_MEMBER_RATIO * max(
                        m.compress_size, 1
                    ):
                        raise UploadError(
                            422, f"zip member {name!r} inflates more than {MAX_MEMBER_RATIO}x: "
                                 "refusing a likely zip bomb"
                        )
                    dst.write(chunk)
            kind = _image_kind(out.read_bytes()[:8]) if written else None
            reason = "empty file" if not written else (
                "not a JPEG or PNG file" if kind is None else _check_image(out, kind)
            )
            if reason:
                out.unlink()
                report.ignored.append(f"{name}: {reason}")
                continue
            report.images.append(out.name)
    if len(report.images) < MIN_IMAGES:
        detail = f"; skipped: {', '.join(report.ignored[:10])}" if report.ignored else ""
        raise UploadError(
            422, f"need at least {MIN_IMAGES} usable images, found {len(report.images)}{detail}"
        )
    return report


def receive_upload(src: BinaryIO, job_dir: Path, limits: UploadLimits) -> UploadReport:
    """Stream an upload into ``job_dir`` and extract its images to ``job_dir/images``.

    On any error ``job_dir`` is removed, so a refused upload leaves nothing behind.
    """
    job_dir.mkdir(parents=True)
    zip_path = job_dir / "upload.zip"
    try:
        save_stream(src, zip_path, limits.max_bytes)
        report = extract_images(zip_path, job_dir / "images", limits)
    except BaseException:
        shutil.rmtree(job_dir, ignore_errors=True)
        raise
    zip_path.unlink()  # the extracted images are what the job reads
    return report
