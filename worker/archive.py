"""The one validator of a zip of drone images: the API's uploads and the CLI's ingest use it.

Everything is written inside the target directory, through names this module makes itself
(never a path taken from the archive), so zip-slip, absolute paths and symlinks cannot escape it.
Work is bounded before it is done:

* the member count and central-directory size are read from the end-of-central-directory
  record (the last bytes of the file) before :mod:`zipfile` parses the central directory;
* the total inflated size is bounded by an absolute cap *and* by a multiple of the archive's
  own size, whatever the size of each member (JPEG/PNG hardly compress: a zip that inflates far
  beyond its own size is a bomb, not photos);
* an image's pixel count is read from its header (JPEG SOF / PNG IHDR) before it is decoded.

Every problem is an :class:`ArchiveError` carrying the HTTP status the API answers with. A
stage module: no settings, no SQL; callers pass :class:`ArchiveLimits`.
"""

from __future__ import annotations

import os
import re
import stat
import struct
import zipfile
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import BinaryIO

from worker.errors import (
    InputError,
    StorageError,
    TooLargeError,
    UnsupportedInputError,
    http_status,
)
from worker.images import IMAGE_SUFFIXES

MIN_IMAGES = 3  # SfM needs at least three views
# Per member: more than this ratio is refused outright, for members above the floor.
MAX_MEMBER_RATIO = 100
RATIO_FLOOR_BYTES = 1 << 20
# Whole archive: the images may inflate to at most this multiple of the archive's size (or the
# floor, for tiny archives), whatever the member sizes.
MAX_ARCHIVE_RATIO = 20
ARCHIVE_FLOOR_BYTES = 8 << 20
# A central-directory entry is 46 bytes plus name, extra field and comment; names of our
# members are short. An archive whose directory is larger than this per member is refused
# before it is parsed.
MAX_ENTRY_BYTES = 46 + 1024
MAX_NAME_CHARS = 100  # generated file names are cut to this (file systems allow 255 bytes)
CHUNK = 1 << 20

_EOCD = struct.Struct("<4s4H2LH")  # end of central directory record, 22 bytes
_EOCD64_LOCATOR = struct.Struct("<4sLQL")  # 20 bytes
_MAX_COMMENT = 0xFFFF


class ArchiveError(InputError):
    """An archive we refuse; its HTTP status comes from :data:`worker.errors.CODES`."""

    @property
    def status(self) -> int:
        return http_status(self)

    @property
    def message(self) -> str:
        return str(self)


class ArchiveTooLarge(ArchiveError, TooLargeError):
    """Over a cap: size, members, inflated bytes."""


class NotAZip(ArchiveError, UnsupportedInputError):
    """The file is no zip archive."""


class ArchiveStoreError(StorageError, ArchiveError):
    """The upload could not be written on our side."""


@dataclass(frozen=True)
class ArchiveLimits:
    max_bytes: int  # the zip file itself
    max_unzipped_bytes: int  # the images inflated, at most (see inflate_budget)
    max_members: int  # entries, folders included
    max_image_pixels: int = 50_000_000  # per decoded image (decompression bombs)


# What the CLI uses (the API reads its own from settings, same defaults).
DEFAULT_LIMITS = ArchiveLimits(max_bytes=1 << 30, max_unzipped_bytes=4 << 30, max_members=1000)


@dataclass
class ArchiveReport:
    images: list[str] = field(default_factory=list)  # file names under images_dir, in zip order
    members: list[str] = field(default_factory=list)  # the member each image came from
    ignored: list[str] = field(default_factory=list)  # "member: reason"


# --- header reading (no decoding) -------------------------------------------------------------


def read_central_directory_bounds(f: BinaryIO, size: int) -> tuple[int, int]:
    """(entries, central directory bytes) from the end-of-central-directory record (Zip64 too).

    Raises NotAZip when the file has no such record (it is not a zip).
    """
    tail_len = min(size, _EOCD.size + _MAX_COMMENT)
    f.seek(size - tail_len)
    tail = f.read(tail_len)
    pos = tail.rfind(b"PK\x05\x06")
    if pos < 0 or len(tail) - pos < _EOCD.size:
        raise NotAZip("the upload is not a zip archive")
    _, _, _, _, entries, cd_size, _, _ = _EOCD.unpack_from(tail, pos)
    if entries == 0xFFFF or cd_size == 0xFFFFFFFF:
        loc = pos - _EOCD64_LOCATOR.size
        if loc >= 0 and tail[loc:loc + 4] == b"PK\x06\x07":
            _, _, rec_offset, _ = _EOCD64_LOCATOR.unpack_from(tail, loc)
            if 0 <= rec_offset < size:
                f.seek(rec_offset)
                rec = f.read(56)
                if len(rec) == 56 and rec[:4] == b"PK\x06\x06":
                    entries, cd_size = struct.unpack_from("<QQ", rec, 32)
    return entries, cd_size


def _jpeg_size(f: BinaryIO) -> tuple[int, int] | None:
    if f.read(2) != b"\xff\xd8":
        return None
    while True:
        if f.read(1) != b"\xff":
            return None  # a segment must start with a marker
        marker = f.read(1)
        while marker == b"\xff":  # fill bytes
            marker = f.read(1)
        if not marker:
            return None
        m = marker[0]
        if m == 0x01 or 0xD0 <= m <= 0xD8:
            continue  # standalone markers carry no length
        if m in (0xD9, 0xDA):
            return None  # end of image / start of scan before any frame header
        seg = f.read(2)
        if len(seg) < 2 or (length := int.from_bytes(seg, "big")) < 2:
            return None
        if 0xC0 <= m <= 0xCF and m not in (0xC4, 0xC8, 0xCC):  # SOFn
            sof = f.read(5)
            if len(sof) < 5:
                return None
            return int.from_bytes(sof[3:5], "big"), int.from_bytes(sof[1:3], "big")
        f.seek(length - 2, os.SEEK_CUR)


def _png_size(f: BinaryIO) -> tuple[int, int] | None:
    head = f.read(24)
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def image_size(path: Path) -> tuple[str, int, int] | None:
    """(kind, width, height) read from the file's header, or None when it is neither a JPEG
    nor a PNG with a readable header. Reads a few bytes per segment, decodes nothing."""
    with open(path, "rb") as f:
        head = f.read(8)
        f.seek(0)
        if head.startswith(b"\xff\xd8\xff"):
            kind, size = "jpeg", _jpeg_size(f)
        elif head.startswith(b"\x89PNG\r\n\x1a\n"):
            kind, size = "png", _png_size(f)
        else:
            return None
    return None if size is None else (kind, *size)


def _check_image(path: Path, kind: str) -> str | None:
    """Why the file is not a decodable image, or None. Decoding is the only honest check; it
    runs only once the header's pixel count passed the cap."""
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


# --- names --------------------------------------------------------------------------------------


def _safe_member_name(name: str) -> str:
    """Reject names that would escape the target if a naive extractor used them."""
    if "\x00" in name or "\\" in name:
        raise ArchiveError(f"unsafe member path {name!r}: backslash or NUL in name")
    path = PurePosixPath(name)
    if path.is_absolute() or re.match(r"^[A-Za-z]:", name):
        raise ArchiveError(f"unsafe member path {name!r}: absolute path")
    if ".." in path.parts:
        raise ArchiveError(f"unsafe member path {name!r}: '..' component")
    return name


def out_name(member: str, used: set[str]) -> str:
    """A file name for ``member`` that no earlier name of this extraction has taken.

    The member's base name, sanitised; on a clash (case-insensitive) ``<stem>_<n><suffix>`` with
    the smallest free n. ``used`` holds every name handed out, generated ones included, so no
    combination of member names can make two members share a file.
    """
    base = re.sub(r"[^A-Za-z0-9._-]", "_", PurePosixPath(member).name).lstrip(".") or "image"
    p = PurePosixPath(base)
    suffix = p.suffix if len(p.suffix) <= 10 else ""
    stem = (p.name[: -len(suffix)] if suffix else p.name)[:MAX_NAME_CHARS] or "image"
    name, n = stem + suffix, 1
    while name.lower() in used:
        n += 1
        name = f"{stem}_{n}{suffix}"
    used.add(name.lower())
    return name


def _is_clutter(name: str) -> bool:
    return PurePosixPath(name).name.startswith(".") or name.startswith("__MACOSX/")


# --- extraction -------------------------------------------------------------------------------


def inflate_budget(archive_bytes: int, limits: ArchiveLimits) -> int:
    """Most bytes the images of an archive of this size may inflate to."""
    return min(limits.max_unzipped_bytes,
               max(ARCHIVE_FLOOR_BYTES, MAX_ARCHIVE_RATIO * archive_bytes))


def extract_images(zip_path: Path, images_dir: Path, limits: ArchiveLimits,
                   min_images: int = MIN_IMAGES) -> ArchiveReport:
    """Extract the usable images of ``zip_path`` into ``images_dir`` (created, must not exist).

    Raises ArchiveError for an unreadable/hostile archive or fewer than ``min_images`` images;
    the caller removes the directory then. Never raises anything else, and no message names a
    path of this machine.
    """
    try:
        return _extract(zip_path, images_dir, limits, min_images)
    except ArchiveError:
        raise
    except OSError as exc:  # our side: disk full, permissions ... never the client's path
        raise ArchiveStoreError(f"could not store the upload: {exc.strerror or exc}") from exc
    except Exception as exc:
        # zipfile reports corrupt data as BadZipFile, EOFError, zlib/lzma/bz2 errors, ValueError,
        # NotImplementedError (unknown method) ... none of them is the client's business.
        msg = str(exc).replace(str(images_dir.parent), "<job>").replace(str(zip_path), "<zip>")
        raise ArchiveError(f"corrupt zip archive: {type(exc).__name__}: {msg}") from exc


def _extract(zip_path: Path, images_dir: Path, limits: ArchiveLimits,
             min_images: int) -> ArchiveReport:
    archive_bytes = zip_path.stat().st_size
    with open(zip_path, "rb") as f:
        entries, cd_size = read_central_directory_bounds(f, archive_bytes)
    if entries > limits.max_members:
        raise ArchiveTooLarge(f"zip has {entries} members, more than the limit of "
                                f"{limits.max_members}")
    if cd_size > max(limits.max_members, 1) * MAX_ENTRY_BYTES:
        raise ArchiveTooLarge(f"zip central directory is {cd_size} bytes, more than "
                                f"{limits.max_members} members need")
    budget = inflate_budget(archive_bytes, limits)
    report = ArchiveReport()
    with zipfile.ZipFile(zip_path) as zf:
        members = zf.infolist()
        if len(members) > limits.max_members:  # the record's count may lie
            raise ArchiveTooLarge(
                f"zip has {len(members)} members, more than the limit of {limits.max_members}"
            )
        for m in members:  # vet every name before writing anything
            _safe_member_name(m.filename)
            # A forged central directory can put a member's header before the file's start
            # (zipfile then seeks to a negative offset: EINVAL, not a storage fault) or past it.
            if not 0 <= m.header_offset < archive_bytes:
                raise ArchiveError(f"zip member {m.filename!r} starts outside the archive")
            if stat.S_ISLNK(m.external_attr >> 16):
                raise ArchiveError(f"zip member {m.filename!r} is a symbolic link")
        wanted = [m for m in members if not m.is_dir()
                  and m.filename.lower().endswith(IMAGE_SUFFIXES) and not _is_clutter(m.filename)]
        declared = sum(m.file_size for m in wanted)
        if declared > budget:
            raise ArchiveTooLarge(_inflate_message(declared, budget, limits))

        images_dir.mkdir(parents=True)
        used: set[str] = set()
        written_total = 0
        for m in members:
            if m.is_dir():
                continue
            name = m.filename
            if m not in wanted:
                report.ignored.append(f"{name}: not an image")
                continue
            if m.flag_bits & 0x1:
                raise ArchiveError(f"zip member {name!r} is encrypted")
            out = images_dir / out_name(name, used)
            # O_EXCL|O_NOFOLLOW: never follow or overwrite anything already in the directory.
            fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
            written = 0
            with os.fdopen(fd, "wb") as dst, zf.open(m) as src:
                while chunk := _inflate(src, name):
                    written += len(chunk)
                    written_total += len(chunk)
                    # The header's sizes may lie: count what actually inflates.
                    if written_total > budget:
                        raise ArchiveTooLarge(_inflate_message(written_total, budget, limits))
                    if written > RATIO_FLOOR_BYTES and written > MAX_MEMBER_RATIO * max(
                        m.compress_size, 1
                    ):
                        raise ArchiveError(
                            f"zip member {name!r} inflates more than {MAX_MEMBER_RATIO}x: "
                            "refusing a likely zip bomb"
                        )
                    dst.write(chunk)
            reason = _image_problem(out, written, limits)
            if reason:
                out.unlink()
                used.discard(out.name.lower())
                report.ignored.append(f"{name}: {reason}")
                continue
            report.images.append(out.name)
            report.members.append(name)
    if len(report.images) < min_images:
        detail = f"; skipped: {', '.join(report.ignored[:10])}" if report.ignored else ""
        raise ArchiveError(
            f"need at least {min_images} usable images, found {len(report.images)}{detail}"
        )
    return report


def _inflate(src: BinaryIO, name: str) -> bytes:
    """The member's next chunk. bz2 reports corrupt data as an OSError without an errno, which
    is the client's broken archive (422), not our disk (503); an OSError with one is ours."""
    try:
        return src.read(CHUNK)
    except OSError as exc:
        if exc.errno is not None:
            raise
        raise ArchiveError(f"corrupt zip member {name!r}: {exc}") from exc


def _inflate_message(size: int, budget: int, limits: ArchiveLimits) -> str:
    if budget < limits.max_unzipped_bytes:
        return (f"zip images inflate to more than {budget} bytes ({size} declared or "
                f"inflated), {MAX_ARCHIVE_RATIO}x the archive's size: refusing a likely zip bomb")
    return (f"zip images inflate to more than the limit of {budget} bytes ({size} declared or "
            "inflated)")


def _image_problem(path: Path, written: int, limits: ArchiveLimits) -> str | None:
    if not written:
        return "empty file"
    with open(path, "rb") as f:
        head = f.read(8)
    if not (head.startswith(b"\xff\xd8\xff") or head.startswith(b"\x89PNG\r\n\x1a\n")):
        return "not a JPEG or PNG file"
    size = image_size(path)
    if size is None:
        return "no readable image header (JPEG SOF / PNG IHDR)"
    kind, w, h = size
    if w <= 0 or h <= 0:
        return f"header declares {w}x{h} pixels"
    if w * h > limits.max_image_pixels:
        return (f"header declares {w}x{h} = {w * h} pixels, more than the limit of "
                f"{limits.max_image_pixels}")
    return _check_image(path, kind)
