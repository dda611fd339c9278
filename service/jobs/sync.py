"""Job inputs and the gallery, fetched from the database by the worker that needs them.

With these, API and workers share only the database and the broker: the API stores a job's
images in SQL (``job_inputs``); the worker that claims the job writes them into its own data
folder. A worker that changed the gallery (index / remove jobs) publishes its files as a new
``gallery_snapshots`` version (one tar: vectors, FAISS index, manifest, extractor state, the
tiles' local features and the tile images); every worker checks the version before a job and,
when its copy is older, fetches the tar, verifies its SHA-256 and swaps it in atomically.

The jobs layer (like :mod:`service.jobs.runner`): it reads SQL and settings; pipeline stages
never do.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import io
import json
import logging
import os
import shutil
import tarfile
import uuid
from collections.abc import Iterator
from pathlib import Path

from service.config import Settings
from service.crud import transfer
from service.crud.gallery import snapshot_tiles
from service.db import session_scope
from worker.errors import ServiceError
from worker.gallery.files import GALLERY_FILES, TILES_DIR, read_manifest
from worker.gallery.local_features import LOCAL_FEATURES_DIR

log = logging.getLogger(__name__)

VERSION_FILE = "snapshot.json"  # {"version": n, "sha256": ...} of the local gallery copy


class SnapshotError(ServiceError):
    """A published gallery snapshot cannot be fetched intact."""


@contextlib.contextmanager
def _lock(settings: Settings) -> Iterator[None]:
    """Workers sharing one data folder sync it one at a time."""
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    with open(settings.data_dir / ".gallery-sync.lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def ensure_inputs(settings: Settings, job_id: str) -> Path:
    """The job's images folder in this worker's data folder, written from SQL when it is not
    there already (another host's upload). Returns the folder."""
    images = settings.jobs_dir / job_id / "images"
    with session_scope(settings.resolved_database_url) as s:
        names = transfer.input_names(session=s, job_id=job_id)
        if not names or all((images / n).is_file() for n in names):
            return images  # same host as the API (or a job without stored inputs)
        tmp = images.with_name(f"images.{uuid.uuid4().hex[:8]}.tmp")
        tmp.mkdir(parents=True)
        for name, data in transfer.iter_inputs(session=s, job_id=job_id):
            (tmp / Path(name).name).write_bytes(data)
    shutil.rmtree(images, ignore_errors=True)
    os.replace(tmp, images)
    log.info("job %s: %d input images fetched from the database", job_id, len(names))
    return images


def local_version(settings: Settings) -> int | None:
    try:
        return int(json.loads((settings.gallery_dir / VERSION_FILE).read_text())["version"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def publish_gallery(settings: Settings) -> int:
    """Publish this worker's gallery files as the next snapshot version; returns it."""
    gdir = settings.gallery_dir
    buf = io.BytesIO()
    with session_scope(settings.resolved_database_url) as s:
        tiles = snapshot_tiles(session=s)
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for name in GALLERY_FILES:
            if (gdir / name).is_file():
                tar.add(gdir / name, arcname=name)
        if (gdir / LOCAL_FEATURES_DIR).is_dir():  # an index run's half-written files stay
            tar.add(gdir / LOCAL_FEATURES_DIR, arcname=LOCAL_FEATURES_DIR,
                    filter=lambda m: None if m.name.endswith(".tmp") else m)
        for row, source in tiles:
            src = Path(source)
            local = gdir / TILES_DIR / f"{row}{src.suffix}"
            path = src if src.is_file() else local
            if path.is_file():
                tar.add(path, arcname=f"{TILES_DIR}/{row}{src.suffix}")
    archive = buf.getvalue()
    digest = hashlib.sha256(archive).hexdigest()
    manifest = read_manifest(gdir)
    with session_scope(settings.resolved_database_url) as s:
        version = transfer.publish_snapshot(session=s, archive=archive, sha256=digest,
                                            manifest=manifest)
    _write_version(gdir, version, digest)
    log.info("gallery snapshot %d published (%d bytes, %d tiles)", version, len(archive),
             len(tiles))
    return version


def _write_version(gdir: Path, version: int, digest: str) -> None:
    gdir.mkdir(parents=True, exist_ok=True)
    tmp = gdir / f"{VERSION_FILE}.tmp"
    tmp.write_text(json.dumps({"version": version, "sha256": digest}))
    os.replace(tmp, gdir / VERSION_FILE)


def sync_gallery(settings: Settings) -> int | None:
    """Make the local gallery the newest published snapshot (no-op when it is). Returns the
    version now local, or None when nothing was ever published."""
    with _lock(settings):
        with session_scope(settings.resolved_database_url) as s:
            latest = transfer.latest_snapshot(session=s)
        if latest is None:
            return None
        version, digest = latest
        if local_version(settings) == version:
            return version
        with session_scope(settings.resolved_database_url) as s:
            archive = transfer.snapshot_archive(session=s, version=version)
        if archive is None:
            raise SnapshotError(f"gallery snapshot {version} vanished while being fetched")
        if hashlib.sha256(archive).hexdigest() != digest:
            raise SnapshotError(f"gallery snapshot {version} fails its SHA-256 check")
        gdir = settings.gallery_dir
        tmp = gdir.with_name(f"gallery.{uuid.uuid4().hex[:8]}.tmp")
        tmp.mkdir(parents=True)
        with tarfile.open(fileobj=io.BytesIO(archive), mode="r") as tar:
            tar.extractall(tmp, filter="data")  # refuses links and paths outside tmp
        _write_version(tmp, version, digest)
        old = gdir.with_name(f"gallery.{uuid.uuid4().hex[:8]}.old")
        if gdir.exists():
            os.replace(gdir, old)
        os.replace(tmp, gdir)
        shutil.rmtree(old, ignore_errors=True)
        log.info("gallery snapshot %d fetched (%d bytes)", version, len(archive))
        return version
