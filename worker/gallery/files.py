"""The gallery's file format under its directory, and the one atomic-replace helper.

* ``vectors.f32``  raw float32 rows, append-only (row r = bytes [r*D*4, (r+1)*D*4)); removed
  tiles leave holes, so rows (= FAISS ids = the tile repository's ``vector_row``) never change;
* ``index.faiss``  the FAISS index over the live rows (:mod:`worker.gallery.faiss_index`);
* ``manifest.json`` extractor name/id, dimension, count, index kind and parameters, generation;
* ``extractor_state.npz`` fitted state of extractors that learn a vocabulary from the gallery;
* ``tiles/<row><suffix>`` tile images, only in a fetched snapshot (``service.jobs.sync``).

:func:`read_manifest` is the reader for those that only describe a gallery (the API's
``GET /gallery``): it needs neither FAISS nor the vectors.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from worker.errors import StateError

MANIFEST_VERSION = 1
MANIFEST = "manifest.json"
VECTORS = "vectors.f32"
INDEX = "index.faiss"
EXTRACTOR_STATE = "extractor_state.npz"
TILES_DIR = "tiles"
# What a snapshot of the gallery carries besides the tile images.
GALLERY_FILES = (VECTORS, INDEX, MANIFEST, EXTRACTOR_STATE)


class GalleryError(StateError):
    """The gallery cannot do what was asked (mixed extractors, unknown tiles, corrupt files)."""


def read_manifest(directory: Path) -> dict[str, Any]:
    """The gallery's manifest; ``{}`` when the directory holds none. Raises GalleryError when
    the file is corrupt."""
    path = Path(directory) / MANIFEST
    if not path.is_file():
        return {}
    try:
        manifest = json.loads(path.read_text())
    except ValueError as exc:
        raise GalleryError(f"corrupt manifest {path}: {exc}") from exc
    if not isinstance(manifest, dict):
        raise GalleryError(f"corrupt manifest {path}: not a JSON object")
    return manifest


def manifest_generation(directory: Path) -> int | None:
    """The generation written last (bumped on every write), None when unreadable."""
    try:
        return int(read_manifest(directory).get("generation", 0))
    except (OSError, ValueError, GalleryError):
        return None


def atomic_replace(path: Path, write: Callable[[Path], None], suffix: str = ".tmp") -> None:
    """Have ``write`` fill a temporary file, fsync it, then rename it over ``path``: readers
    see the old file or the new one, never a torn one."""
    tmp = path.with_name(path.name + suffix)
    write(tmp)
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def write_manifest(directory: Path, manifest: dict[str, Any]) -> None:
    data = json.dumps(manifest, indent=2).encode()
    atomic_replace(Path(directory) / MANIFEST, lambda tmp: tmp.write_bytes(data))


def write_extractor_state(directory: Path, state: dict[str, np.ndarray]) -> None:
    atomic_replace(Path(directory) / EXTRACTOR_STATE, lambda tmp: np.savez(tmp, **state),
                   ".tmp.npz")


def read_extractor_state(directory: Path) -> dict[str, np.ndarray] | None:
    path = Path(directory) / EXTRACTOR_STATE
    if not path.is_file():
        return None
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


class VectorFile:
    """``vectors.f32``: rows appended and synced, read back through a memory map."""

    def __init__(self, directory: Path) -> None:
        self.path = Path(directory) / VECTORS

    def append(self, vectors: np.ndarray) -> np.ndarray:
        """Append ``vectors`` [N, D] (synced on return); returns their row numbers."""
        d = vectors.shape[1]
        size = self.path.stat().st_size if self.path.exists() else 0
        first = size // (4 * d)  # bytes past the last whole row are a torn append: drop
        with open(self.path, "r+b" if size else "wb") as fh:
            fh.seek(first * 4 * d)
            fh.write(np.ascontiguousarray(vectors, dtype=np.float32).tobytes())
            fh.flush()
            os.fsync(fh.fileno())
        return np.arange(first, first + len(vectors), dtype=np.int64)

    def rows(self, rows: np.ndarray, d: int) -> Rows:
        """Rows ``rows`` of the file seen as [R, d], read lazily (no N x D copy)."""
        if not len(rows):
            return Rows(np.zeros((0, d), np.float32), rows)
        mm = np.memmap(self.path, dtype=np.float32, mode="r")
        if int(rows.max()) >= mm.size // d:
            raise GalleryError(f"{self.path} is shorter than the database's rows")
        return Rows(mm[: mm.size // d * d].reshape(-1, d), rows)


class Rows:
    """Rows ``rows`` of a [R, D] memory map, read when indexed (``build_index`` reads a
    training sample, then chunks)."""

    def __init__(self, mm: np.ndarray, rows: np.ndarray) -> None:
        self._mm, self._rows = mm, rows

    @property
    def shape(self) -> tuple[int, int]:
        return len(self._rows), self._mm.shape[1]

    def __len__(self) -> int:
        return len(self._rows)

    def __getitem__(self, key: Any) -> np.ndarray:
        return np.asarray(self._mm[self._rows[key]], dtype=np.float32)
