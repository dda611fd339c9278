"""Which files are images: the one list of suffixes every reader of drone images and tiles uses."""

from __future__ import annotations

from pathlib import Path

# Drone images: what uploads, ingest, SfM and the dataset readers accept.
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
# Satellite tiles: anything OpenCV decodes that tile providers ship.
TILE_SUFFIXES = (*IMAGE_SUFFIXES, ".tif", ".tiff", ".bmp", ".webp")


def is_image(path: Path | str, suffixes: tuple[str, ...] = IMAGE_SUFFIXES) -> bool:
    return Path(path).suffix.lower() in suffixes


def image_files(folder: Path, suffixes: tuple[str, ...] = IMAGE_SUFFIXES) -> list[Path]:
    """The image files directly in ``folder``, sorted by name."""
    return sorted(p for p in Path(folder).iterdir() if p.is_file() and is_image(p, suffixes))
