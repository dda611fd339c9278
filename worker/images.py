"""Which files are images (the one list of suffixes every reader of drone images and tiles uses),
and reading and writing them without handing OpenCV a path."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

# Drone images: what uploads, ingest, SfM and the dataset readers accept.
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
# Satellite tiles: anything OpenCV decodes that tile providers ship.
TILE_SUFFIXES = (*IMAGE_SUFFIXES, ".tif", ".tiff", ".bmp", ".webp")


def is_image(path: Path | str, suffixes: tuple[str, ...] = IMAGE_SUFFIXES) -> bool:
    return Path(path).suffix.lower() in suffixes


def image_files(folder: Path, suffixes: tuple[str, ...] = IMAGE_SUFFIXES) -> list[Path]:
    """The image files directly in ``folder``, sorted by name."""
    return sorted(p for p in Path(folder).iterdir() if p.is_file() and is_image(p, suffixes))


# OpenCV's own file functions (imread, imwrite) take the path as UTF-8 and crash the whole
# process (SIGSEGV, cv2 5.1) on one that is not, such as a file name of raw bytes in a dataset
# folder. Bytes are read and written by Python instead and coded in memory; imdecode applies
# the EXIF orientation as imread does.
def read_image(path: Path | str, flags: int | None = None) -> Any:
    """The decoded image (OpenCV's BGR, ``IMREAD_COLOR`` unless ``flags``), or None when the
    file cannot be read or decoded."""
    import cv2
    import numpy as np

    try:
        data = np.fromfile(path, np.uint8)
    except (OSError, ValueError):
        return None
    if not data.size:
        return None
    return cv2.imdecode(data, cv2.IMREAD_COLOR if flags is None else flags)


def write_image(path: Path | str, img: Any, params: Sequence[int] = ()) -> bool:
    """Encode ``img`` by the path's suffix and write it; False when either fails."""
    import cv2

    ok, buf = cv2.imencode(Path(path).suffix, img, list(params))
    if not ok:
        return False
    try:
        Path(path).write_bytes(buf.tobytes())
    except OSError:
        return False
    return True
