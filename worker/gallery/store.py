"""The indexed gallery: vectors + FAISS index on disk, tile metadata in SQL.

Files under ``settings.gallery_dir``:

* ``vectors.f32``  raw float32 rows, append-only (row r = bytes [r*D*4, (r+1)*D*4)); removed
  tiles leave holes, so rows (= FAISS ids = ``GalleryTile.vector_row``) never change;
* ``index.faiss``  the FAISS index over the live rows;
* ``manifest.json`` extractor name/id, dimension, count, index kind and parameters;
* ``extractor_state.npz`` fitted state of extractors that learn a vocabulary from the gallery.

Write order makes a crash recoverable: vectors are appended and synced, then the SQL rows are
committed, then index and manifest are atomically replaced. ``open`` compares the index with the
SQL rows and rebuilds the index from ``vectors.f32`` if they disagree.
"""

from __future__ import annotations

import fcntl
import json
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import faiss
import numpy as np
from sqlalchemy import delete, select

from service.config import Settings
from service.db import session_scope
from service.models.gallery import GalleryTile
from worker.errors import StateError
from worker.features import FeatureExtractor, get_extractor
from worker.gallery.index import (
    IndexParams,
    build_index,
    choose_params,
    outgrown,
    remove_ids,
    set_search_params,
)
from worker.gallery.index import search as index_search
from worker.gallery.ingest import TileRecord

MANIFEST_VERSION = 1


class GalleryError(StateError):
    """The gallery cannot do what was asked (mixed extractors, unknown tiles, corrupt files)."""


@dataclass(frozen=True)
class SearchHit:
    tile_id: str
    score: float
    metadata: dict[str, Any]


def _atomic_replace(path: Path, write: Callable[[Path], None], suffix: str = ".tmp") -> None:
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


def _atomic_write(path: Path, data: bytes) -> None:
    _atomic_replace(path, lambda tmp: tmp.write_bytes(data))


def _atomic_write_index(path: Path, index: faiss.Index) -> None:
    # Streamed by faiss: no in-memory copy of a multi-GB index.
    _atomic_replace(path, lambda tmp: faiss.write_index(index, str(tmp)))


class Gallery:
    """Open with :meth:`open`; ``add``/``remove`` write through to disk and SQL immediately."""

    def __init__(self, directory: Path, db_url: str) -> None:
        self.dir = Path(directory)
        self.db_url = db_url
        # Fetched extractor weights (``geoloc weights fetch``); set by open().
        self.weights_dir: Path | None = None
        self.manifest: dict[str, Any] = {}
        self.index: faiss.Index | None = None
        self._row_of: dict[str, int] = {}
        self._tile_of: dict[int, str] = {}
        self._load()

    @classmethod
    def open(cls, settings: Settings | Path | str, db_url: str | None = None) -> Gallery:
        """The gallery of ``settings`` (its ``gallery_dir`` and database), or of a data
        directory plus ``db_url``. The schema must exist (``service.db.upgrade_database``)."""
        if isinstance(settings, Settings):
            gallery = cls(settings.gallery_dir, db_url or settings.resolved_database_url)
            gallery.weights_dir = settings.weights_dir
            return gallery
        data_dir = Path(settings)
        if db_url is None:
            db_url = f"sqlite:///{(data_dir / 'geoloc.sqlite3').resolve()}"
        gallery = cls(data_dir / "gallery", db_url)
        gallery.weights_dir = data_dir / "weights"
        return gallery

    # -- properties ---------------------------------------------------------------------------
    @property
    def extractor_name(self) -> str | None:
        return self.manifest.get("extractor_name")

    @property
    def extractor_id(self) -> str | None:
        return self.manifest.get("extractor_id")

    @property
    def dim(self) -> int | None:
        return self.manifest.get("dim")

    @property
    def params(self) -> IndexParams | None:
        p = self.manifest.get("index")
        return IndexParams.from_json(p) if p else None

    def __len__(self) -> int:
        return len(self._row_of)

    def __contains__(self, tile_id: object) -> bool:
        return tile_id in self._row_of

    def tile_ids(self) -> list[str]:
        return sorted(self._row_of, key=self._row_of.__getitem__)

    # -- loading ------------------------------------------------------------------------------
    @property
    def _manifest_path(self) -> Path:
        return self.dir / "manifest.json"

    @property
    def _vectors_path(self) -> Path:
        return self.dir / "vectors.f32"

    @property
    def _index_path(self) -> Path:
        return self.dir / "index.faiss"

    @property
    def _state_path(self) -> Path:
        return self.dir / "extractor_state.npz"

    def _load(self) -> None:
        with session_scope(self.db_url) as s:
            rows = s.execute(select(GalleryTile.tile_id, GalleryTile.vector_row)).all()
        self._row_of = {t: r for t, r in rows}
        self._tile_of = {r: t for t, r in rows}
        if self._manifest_path.is_file():
            try:
                self.manifest = json.loads(self._manifest_path.read_text())
            except ValueError as exc:
                raise GalleryError(f"corrupt manifest {self._manifest_path}: {exc}") from exc
        elif rows:
            raise GalleryError(
                f"the database lists {len(rows)} gallery tiles but {self._manifest_path} is "
                "missing: the gallery directory does not belong to this database"
            )
        if not self.manifest:
            return
        if not rows and self.manifest.get("count", 0) > 0:
            raise GalleryError(
                f"{self.dir} holds {self.manifest['count']} tiles but the database lists none: "
                "is GEOLOC_DATABASE_URL the database this gallery was indexed into?"
            )
        if self._index_path.is_file():
            self.index = faiss.read_index(str(self._index_path))
            set_search_params(self.index, self.params)  # type: ignore[arg-type]
        if self.index is None or self.index.ntotal != len(rows):
            self._rebuild()  # a crash between SQL commit and index write, or a lost index file

    def _row_reader(self, rows: np.ndarray) -> _Rows:
        d = self.dim or 0
        if not len(rows):
            return _Rows(np.zeros((0, d), np.float32), rows)
        mm = np.memmap(self._vectors_path, dtype=np.float32, mode="r")
        if int(rows.max()) >= mm.size // d:
            raise GalleryError(f"{self._vectors_path} is shorter than the database's rows")
        return _Rows(mm[: mm.size // d * d].reshape(-1, d), rows)

    def _read_rows(self, rows: np.ndarray) -> np.ndarray:
        return self._row_reader(rows)[:]

    def _rebuild(self, params: IndexParams | None = None) -> None:
        rows = np.array(sorted(self._tile_of), dtype=np.int64)
        params = params or choose_params(len(rows), self.dim or 0)
        # Read in chunks by build_index: a rebuild never holds all N x D vectors in memory.
        self.index = build_index(self._row_reader(rows), rows, params)
        self.manifest["index"] = params.to_json()
        self.manifest["trained_n"] = len(rows)
        self._write_index()

    def _write_index(self, persist_index: bool = True) -> None:
        """Write the manifest (cheap) and, unless deferred, the index file (large: ~D*4 bytes
        per tile). A deferred or lost index file is rebuilt from ``vectors.f32`` on open."""
        assert self.index is not None
        if persist_index:
            _atomic_write_index(self._index_path, self.index)
        self.manifest.update(count=len(self), version=MANIFEST_VERSION)
        self.manifest["index_kind"] = self.manifest["index"]["kind"]
        self.manifest["generation"] = self.manifest.get("generation", 0) + 1
        _atomic_write(self._manifest_path, json.dumps(self.manifest, indent=2).encode())

    def flush(self) -> None:
        """Persist the index after ``add(..., persist_index=False)`` calls."""
        with self._locked():
            if self.index is not None:
                self._write_index()

    def _disk_generation(self) -> int | None:
        try:
            return int(json.loads(self._manifest_path.read_text()).get("generation", 0))
        except (OSError, ValueError):
            return None

    @contextmanager
    def _locked(self) -> Iterator[None]:
        """One writer at a time per gallery directory (CLI runs, Celery tasks)."""
        self.dir.mkdir(parents=True, exist_ok=True)
        with open(self.dir / ".lock", "w") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                # Another writer may have changed things since we loaded: start from disk.
                if self._disk_generation() != (
                    self.manifest.get("generation", 0) if self.manifest else None
                ):
                    self._load()
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    # -- extractor ----------------------------------------------------------------------------
    def check_extractor(self, extractor: FeatureExtractor) -> None:
        if self.extractor_id is not None and extractor.id != self.extractor_id:
            raise GalleryError(
                f"this gallery holds vectors of extractor {self.extractor_name!r} "
                f"(id {self.extractor_id}); refusing vectors of {extractor.name!r} "
                f"(id {extractor.id}). Index with the same extractor and weights, or remove the "
                f"gallery ({self.dir} and its tiles) to re-index with another."
            )

    def load_extractor(
        self, device: str = "cpu", weights: Path | str | None = None, **options: Any
    ) -> FeatureExtractor:
        """The extractor that made this gallery's vectors, with its fitted state restored."""
        if self.extractor_name is None:
            raise GalleryError("the gallery is empty: no extractor recorded yet")
        opts = {**self.manifest.get("extractor_options", {}), **options}
        ext = get_extractor(
            self.extractor_name, weights, device, weights_dir=self.weights_dir, **opts
        )
        if self._state_path.is_file():
            with np.load(self._state_path) as z:
                ext.load_state({k: z[k] for k in z.files})
        self.check_extractor(ext)
        return ext

    # -- writing ------------------------------------------------------------------------------
    def add(
        self,
        tiles: Sequence[TileRecord],
        vectors: np.ndarray,
        extractor: FeatureExtractor,
        extractor_options: dict[str, Any] | None = None,
        persist_index: bool = True,
    ) -> int:
        """Index ``tiles`` with their ``vectors`` [N, D] made by ``extractor``; returns N.

        Vectors and SQL rows are durable on return. With ``persist_index=False`` the index file
        is written later (:meth:`flush`), which bulk ingest uses to avoid rewriting a large
        index per chunk."""
        vectors = np.ascontiguousarray(vectors, dtype=np.float32)
        if vectors.ndim != 2 or len(vectors) != len(tiles):
            raise GalleryError(f"expected {len(tiles)} vectors, got shape {vectors.shape}")
        if not len(tiles):
            return 0
        ids = [t.tile_id for t in tiles]
        if len(set(ids)) != len(ids):
            raise GalleryError("duplicate tile ids in one add()")
        with self._locked():
            self.check_extractor(extractor)
            if self.dim is not None and vectors.shape[1] != self.dim:
                raise GalleryError(f"vectors have dimension {vectors.shape[1]}, not {self.dim}")
            dup = [t for t in ids if t in self._row_of]
            if dup:
                raise GalleryError(f"already indexed: {', '.join(dup[:5])}")
            if not self.manifest:
                self.manifest = {
                    "extractor_name": extractor.name,
                    "extractor_id": extractor.id,
                    "extractor_options": extractor_options or {},
                    "dim": int(vectors.shape[1]),
                }
                state = extractor.state()
                if state:
                    _atomic_write_npz(self._state_path, state)
            d = self.dim
            assert d is not None
            size = self._vectors_path.stat().st_size if self._vectors_path.exists() else 0
            first = size // (4 * d)  # bytes past the last whole row are a torn append: drop
            with open(self._vectors_path, "r+b" if size else "wb") as fh:
                fh.seek(first * 4 * d)
                fh.write(vectors.tobytes())
                fh.flush()
                os.fsync(fh.fileno())
            rows = np.arange(first, first + len(tiles), dtype=np.int64)
            with session_scope(self.db_url) as s:
                s.add_all(
                    GalleryTile(
                        tile_id=t.tile_id,
                        source_path=str(t.path),
                        lat=t.lat,
                        lon=t.lon,
                        extent_m=t.extent_m,
                        rotation=t.rotation,
                        extractor_id=extractor.id,
                        vector_row=int(r),
                    )
                    for t, r in zip(tiles, rows, strict=True)
                )
            for t, r in zip(ids, rows, strict=True):
                self._row_of[t], self._tile_of[int(r)] = int(r), t
            self._update_index(vectors, rows, persist_index)
        return len(tiles)

    def _update_index(self, vectors: np.ndarray, rows: np.ndarray, persist: bool) -> None:
        want = choose_params(len(self), self.dim or 0)
        have = self.params
        # Rebuild when the kind changes or a trained index (IVF, PQ) has outgrown its training.
        if (
            self.index is None
            or have is None
            or want.kind != have.kind
            or outgrown(have, len(self), self.manifest.get("trained_n", 0))
        ):
            self._rebuild(want)
            return
        self.index.add_with_ids(vectors, rows)
        self._write_index(persist)

    def remove(self, tile_ids: Iterable[str]) -> int:
        """Drop tiles from index and database; unknown ids are an error. Returns the count."""
        tile_ids = list(dict.fromkeys(tile_ids))
        with self._locked():
            unknown = [t for t in tile_ids if t not in self._row_of]
            if unknown:
                raise GalleryError(f"not in the gallery: {', '.join(unknown[:5])}")
            if not tile_ids:
                return 0
            rows = np.array([self._row_of[t] for t in tile_ids], dtype=np.int64)
            with session_scope(self.db_url) as s:
                for i in range(0, len(tile_ids), 500):
                    s.execute(
                        delete(GalleryTile).where(GalleryTile.tile_id.in_(tile_ids[i : i + 500]))
                    )
            for t, r in zip(tile_ids, rows, strict=True):
                del self._row_of[t], self._tile_of[int(r)]
            assert self.index is not None
            if self.params is None or self.params.kind == "hnsw":
                self._rebuild()  # HNSW cannot delete
            else:
                remove_ids(self.index, self.params, rows)
                self._write_index()
        return len(tile_ids)

    # -- reading ------------------------------------------------------------------------------
    def search(self, vectors: np.ndarray, k: int = 10) -> list[list[SearchHit]]:
        """Top-``k`` tiles by inner product for each query row of ``vectors`` [Q, D]."""
        q = np.ascontiguousarray(np.atleast_2d(vectors), dtype=np.float32)
        if self.index is None or not len(self):
            return [[] for _ in range(len(q))]
        if q.shape[1] != self.dim:
            raise GalleryError(f"query dimension {q.shape[1]} != gallery dimension {self.dim}")
        # At least 10 so an approximate index hands >= 10 * k_factor candidates to the exact
        # re-ranking.
        k_eff = min(max(k, 10), len(self))
        assert self.params is not None
        scores, rows = index_search(self.index, self.params, q, k_eff)
        scores, rows = scores[:, :k], rows[:, :k]
        found = {int(r) for r in rows.ravel() if r >= 0}
        meta = self._metadata_by_row(found)
        return [
            [
                SearchHit(self._tile_of[int(r)], float(sc), meta[int(r)])
                for sc, r in zip(srow, rrow, strict=True)
                if r >= 0 and int(r) in meta
            ]
            for srow, rrow in zip(scores, rows, strict=True)
        ]

    def _metadata_by_row(self, rows: set[int]) -> dict[int, dict[str, Any]]:
        if not rows:
            return {}
        with session_scope(self.db_url) as s:
            tiles = s.scalars(select(GalleryTile).where(GalleryTile.vector_row.in_(rows))).all()
        return {t.vector_row: t.to_json() for t in tiles}

    def _rows(self, tile_ids: Sequence[str]) -> np.ndarray:
        unknown = [t for t in tile_ids if t not in self._row_of]
        if unknown:
            raise KeyError(f"not in the gallery: {', '.join(unknown[:5])}")
        return np.array([self._row_of[t] for t in tile_ids], dtype=np.int64)

    def vectors_of(self, tile_ids: Sequence[str]) -> np.ndarray:
        """Reference vectors r_k [len(tile_ids), D] as indexed (the fusion step needs them)."""
        return self._read_rows(self._rows(list(tile_ids)))

    def metadata(self, tile_id: str) -> dict[str, Any]:
        return self._metadata_by_row({int(self._rows([tile_id])[0])})[self._row_of[tile_id]]

    def image_path(self, tile_id: str) -> Path:
        """The tile's image file (for local-feature verification of candidates): where it was
        indexed from, or the copy a fetched gallery snapshot holds (``tiles/<row><suffix>``)."""
        source = Path(self.metadata(tile_id)["source_path"])
        copy = self.dir / "tiles" / f"{self._row_of[tile_id]}{source.suffix}"
        return source if source.is_file() or not copy.is_file() else copy


class _Rows:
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


def _atomic_write_npz(path: Path, state: dict[str, np.ndarray]) -> None:
    _atomic_replace(path, lambda tmp: np.savez(tmp, **state), ".tmp.npz")
