"""Receiving a job's zip of drone images: stream it into the job folder, check it, extract images.

The checks themselves live in :mod:`worker.archive`, the one validator the CLI's ingest uses
too; this module adds the streaming side. Every problem is an :class:`UploadError` carrying the
HTTP status the API answers with.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import BinaryIO

from worker.archive import (
    MIN_IMAGES,
    ArchiveError,
    ArchiveLimits,
    ArchiveReport,
    ArchiveTooLarge,
    extract_images,
)

UploadError = ArchiveError
UploadLimits = ArchiveLimits
UploadReport = ArchiveReport
UPLOAD_NAME = "upload.zip"
CHUNK = 1 << 20

__all__ = ["MIN_IMAGES", "UploadError", "UploadLimits", "UploadReport", "ZipSink",
           "extract_images", "receive_upload", "save_stream", "too_large"]


def too_large(limit: int, what: str = "upload") -> UploadError:
    """The one 413 of the API (its body is ``{"detail": <this message>}``)."""
    return ArchiveTooLarge(f"{what} exceeds the limit of {limit} bytes")


class ZipSink:
    """Writes an upload's bytes as they arrive to ``job_dir/upload.zip``, never past the cap.

    ``job_dir`` is created (it must not exist); :meth:`discard` removes it again.
    """

    def __init__(self, job_dir: Path, max_bytes: int) -> None:
        self.job_dir, self.max_bytes, self.size = job_dir, max_bytes, 0
        job_dir.mkdir(parents=True)
        self.path = job_dir / UPLOAD_NAME
        self._out: BinaryIO | None = open(self.path, "xb")  # noqa: SIM115 - closed in close()

    def write(self, data: bytes) -> None:
        self.size += len(data)
        if self.size > self.max_bytes:
            raise too_large(self.max_bytes)
        assert self._out is not None
        self._out.write(data)

    def close(self) -> None:
        if self._out is not None:
            self._out.close()
            self._out = None

    def discard(self) -> None:
        self.close()
        shutil.rmtree(self.job_dir, ignore_errors=True)

    def extract(self, limits: UploadLimits) -> UploadReport:
        """Close the zip, extract its images to ``job_dir/images`` and delete it. On any error
        the whole job directory is removed, so a refused upload leaves nothing behind."""
        self.close()
        try:
            if self.size == 0:
                raise UploadError("the upload is empty")
            report = extract_images(self.path, self.job_dir / "images", limits)
        except BaseException:
            self.discard()
            raise
        self.path.unlink()  # the extracted images are what the job reads
        return report


def save_stream(src: BinaryIO, dest: Path, max_bytes: int) -> int:
    """Copy ``src`` to ``dest`` in chunks, stopping as soon as it exceeds ``max_bytes``."""
    total = 0
    with open(dest, "xb") as out:
        while chunk := src.read(CHUNK):
            total += len(chunk)
            if total > max_bytes:
                raise too_large(max_bytes)
            out.write(chunk)
    return total


def receive_upload(src: BinaryIO, job_dir: Path, limits: UploadLimits) -> UploadReport:
    """Stream a file-like upload into ``job_dir`` and extract its images to ``job_dir/images``.

    On any error ``job_dir`` is removed, so a refused upload leaves nothing behind.
    """
    sink = ZipSink(job_dir, limits.max_bytes)
    try:
        while chunk := src.read(CHUNK):
            sink.write(chunk)
    except BaseException:
        sink.discard()
        raise
    return sink.extract(limits)
