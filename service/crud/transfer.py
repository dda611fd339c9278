"""What travels through the database so that API and workers share no disk: a job's input
images (written by the API, read by the worker that runs it) and versioned gallery snapshots
(published by the worker that changed the gallery, fetched by the others)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from sqlalchemy import delete, func, insert, select
from sqlalchemy.orm import Session

from service.models.gallery import GallerySnapshot
from service.models.jobs import JobInput

KEEP_SNAPSHOTS = 2  # the latest, and the one a slow worker may still be fetching


def store_inputs(*, session: Session, job_id: str, images_dir: Path, names: list[str]) -> None:
    """One row per image, inserted one at a time (memory holds one image, not the upload)."""
    for name in names:
        session.execute(insert(JobInput).values(job_id=job_id, name=name,
                                                data=(images_dir / name).read_bytes()))


def input_names(*, session: Session, job_id: str) -> list[str]:
    return list(session.scalars(select(JobInput.name).where(JobInput.job_id == job_id)
                                .order_by(JobInput.id)))


def iter_inputs(*, session: Session, job_id: str) -> Iterator[tuple[str, bytes]]:
    for input_id, name in session.execute(select(JobInput.id, JobInput.name)
                                          .where(JobInput.job_id == job_id)
                                          .order_by(JobInput.id)).all():
        yield name, session.scalar(select(JobInput.data).where(JobInput.id == input_id)) or b""


def latest_snapshot(*, session: Session) -> tuple[int, str] | None:
    """(version, sha256) of the newest gallery snapshot, or None."""
    row = session.execute(select(GallerySnapshot.version, GallerySnapshot.sha256)
                          .order_by(GallerySnapshot.version.desc()).limit(1)).first()
    return (int(row[0]), str(row[1])) if row else None


def latest_manifest(*, session: Session) -> dict[str, Any] | None:
    return session.scalar(select(GallerySnapshot.manifest)
                          .order_by(GallerySnapshot.version.desc()).limit(1))


def snapshot_archive(*, session: Session, version: int) -> bytes | None:
    return session.scalar(select(GallerySnapshot.archive)
                          .where(GallerySnapshot.version == version))


def publish_snapshot(*, session: Session, archive: bytes, sha256: str,
                     manifest: dict[str, Any]) -> int:
    snap = GallerySnapshot(sha256=sha256, size=len(archive), manifest=manifest, archive=archive)
    session.add(snap)
    session.flush()
    newest = session.scalar(select(func.max(GallerySnapshot.version))) or snap.version
    session.execute(delete(GallerySnapshot)
                    .where(GallerySnapshot.version <= newest - KEEP_SNAPSHOTS))
    return int(snap.version)
