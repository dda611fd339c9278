"""Scene ingest: a folder or zip of drone photos -> validated working images for SfM.

Images are decoded with OpenCV (which applies the EXIF orientation), optionally downscaled to a
working size and written as PNG copies into the job's image folder, so COLMAP and the splat
trainer see exactly the pixels that were validated. The paper "averagely selects N_v images":
:func:`even_subsample` keeps evenly spaced images of the name-sorted sequence, which preserves
the order that sequential matching relies on.
"""

from __future__ import annotations

import logging
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import TypeVar

import cv2
import numpy as np

from worker.errors import InputError
from worker.images import IMAGE_SUFFIXES, read_image, write_image

log = logging.getLogger(__name__)
T = TypeVar("T")
MAX_STEM_CHARS = 100  # of a working copy's name, as worker.archive cuts the uploads'



class IngestError(InputError):
    """The input cannot give a usable image list. ``bad_files`` names what was rejected."""

    def __init__(self, reason: str, bad_files: list[tuple[str, str]] | None = None) -> None:
        self.reason = reason
        self.bad_files = list(bad_files or [])
        detail = "; ".join(f"{n}: {why}" for n, why in self.bad_files[:20])
        super().__init__(f"{reason}" + (f" ({detail})" if detail else ""))


@dataclass(frozen=True)
class IngestConfig:
    n_views: int | None = None  # N_v: keep this many evenly spaced images (None: all)
    max_size: int | None = None  # downscale so the longer side is at most this (None: keep)
    strict: bool = False  # True: any unreadable/non-image file is an error, not a skip
    min_images: int = 1


@dataclass
class IngestResult:
    images: list[Path]  # working copies, in sequence order
    source_names: list[str]  # the original relative names, same order
    sizes: list[tuple[int, int]]  # (width, height) of each working copy
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (name, reason)
    n_valid: int = 0  # decodable images before sub-sampling

    @property
    def image_dir(self) -> Path:
        return self.images[0].parent

    @property
    def uniform_size(self) -> bool:
        return len(set(self.sizes)) == 1


def natural_key(name: str) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def even_subsample(items: list[T], n: int | None) -> list[T]:
    """``n`` evenly spaced items including the first and last (all if ``n`` >= len)."""
    if n is None or n >= len(items):
        return list(items)
    if n < 1:
        raise ValueError(f"n_views must be >= 1, got {n}")
    idx = np.round(np.linspace(0, len(items) - 1, n)).astype(int)
    return [items[i] for i in idx]


def _safe_extract(zip_path: Path, dest: Path, skipped: list[tuple[str, str]]) -> dict[str, str]:
    """Extract image members into ``dest`` (must not exist) with the API's own validator and
    caps (:mod:`worker.archive`); returns extracted file name -> member name."""
    from worker.archive import DEFAULT_LIMITS, ArchiveError, NotAZip, extract_images

    try:
        report = extract_images(zip_path, dest, DEFAULT_LIMITS, min_images=0)
    except ArchiveError as exc:
        if isinstance(exc, NotAZip):
            raise IngestError(f"{zip_path.name} is not a valid zip archive") from exc
        raise IngestError(f"{zip_path.name}: {exc.message}") from exc
    for entry in report.ignored:
        member, _, why = entry.partition(": ")
        if not _ignorable(PurePosixPath(member)):
            skipped.append((member, why))
    return dict(zip(report.images, report.members, strict=True))


def _ignorable(rel: PurePosixPath) -> bool:
    # OS clutter (macOS resource forks, hidden files) is not the user's data.
    return any((p.startswith(".") and p not in (".", "..")) or p == "__MACOSX" for p in rel.parts)


def ingest_images(source: Path, out_dir: Path, cfg: IngestConfig | None = None) -> IngestResult:
    """Stage function: validate ``source`` (folder or .zip) and write working copies to
    ``out_dir/images``. Raises :class:`IngestError` when nothing usable remains."""
    cfg = cfg or IngestConfig()
    log.info("ingest %s -> %s with %s", source, out_dir, cfg)
    source, out_dir = Path(source), Path(out_dir)
    skipped: list[tuple[str, str]] = []
    if not source.exists():
        raise IngestError(f"input {source} does not exist")
    if source.is_file():
        if source.suffix.lower() != ".zip":
            raise IngestError(f"input {source.name} is neither a folder nor a .zip archive")
        root = out_dir / "upload"
        if root.exists():
            shutil.rmtree(root)
        out_dir.mkdir(parents=True, exist_ok=True)
        members = _safe_extract(source, root, skipped)
    else:
        root, members = source, {}

    candidates: list[tuple[str, Path]] = []
    for p in root.rglob("*"):
        rel = p.relative_to(root)
        if not p.is_file() or _ignorable(PurePosixPath(rel.as_posix())):
            continue
        if p.suffix.lower() not in IMAGE_SUFFIXES:
            skipped.append((rel.as_posix(), "not a JPEG/PNG file"))
            continue
        candidates.append((members.get(rel.as_posix(), rel.as_posix()), p))
    candidates.sort(key=lambda c: natural_key(c[0]))

    decoded: list[tuple[str, np.ndarray]] = []
    for name, p in candidates:
        img = read_image(p)  # applies EXIF orientation
        if img is None or img.size == 0:
            skipped.append((name, "unreadable or corrupt image data"))
            continue
        decoded.append((name, img))
    if cfg.strict and skipped:
        raise IngestError(f"{len(skipped)} input file(s) rejected", skipped)
    if len(decoded) < cfg.min_images:
        raise IngestError(
            f"{len(decoded)} readable image(s) in {source.name}, need >= {cfg.min_images}",
            skipped,
        )
    n_valid = len(decoded)
    decoded = even_subsample(decoded, cfg.n_views)

    img_dir = out_dir / "images"
    if img_dir.exists():
        shutil.rmtree(img_dir)
    img_dir.mkdir(parents=True)
    paths, names, sizes = [], [], []
    for k, (name, img) in enumerate(decoded):
        h, w = img.shape[:2]
        if cfg.max_size and max(h, w) > cfg.max_size:
            s = cfg.max_size / max(h, w)
            img = cv2.resize(
                img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA
            )
        # Cut: a source name may use all 255 bytes a file system allows, the copy adds 9.
        stem = re.sub(r"[^A-Za-z0-9_.-]", "_", PurePosixPath(name).stem)[:MAX_STEM_CHARS]
        out = img_dir / f"{k:04d}_{stem}.png"
        if not write_image(out, img):
            raise OSError(f"could not write {out}")
        paths.append(out)
        names.append(name)
        sizes.append((img.shape[1], img.shape[0]))
    for name, why in skipped:
        log.warning("skipped %s: %s", name, why)
    log.info("ingested %d of %d readable images (%d skipped)", len(paths), n_valid, len(skipped))
    return IngestResult(paths, names, sizes, skipped, n_valid)
