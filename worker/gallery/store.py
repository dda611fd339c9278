"""The indexed gallery: vectors and FAISS index on disk, tile metadata behind a repository.

The pieces: the file format (:mod:`worker.gallery.files`), the writer lock
(:mod:`worker.gallery.lock`), the FAISS index's lifecycle (:mod:`worker.gallery.live_index`) and
the tile rows (:class:`worker.gallery.tiles.TileRepository`; the service keeps them in SQL,
``service.jobs.gallery.open_gallery``). This module only orders them.

Write order makes a crash recoverable: vectors are appended and synced, then the tile rows are
committed, then index and manifest are atomically replaced. Opening compares the index with the
tile rows and rebuilds the index from ``vectors.f32`` if they disagree.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from worker.features import FeatureExtractor, get_extractor
from worker.gallery.files import (
    MANIFEST_VERSION,
    TILES_DIR,
    GalleryError,
    VectorFile,
    manifest_generation,
    read_extractor_state,
    read_manifest,
    write_extractor_state,
    write_manifest,
)
from worker.gallery.index import IndexParams, choose_params
from worker.gallery.index import search as index_search
from worker.gallery.ingest import TileRecord
from worker.gallery.live_index import LiveIndex
from worker.gallery.local_features import LocalFeatureStore, TileRecipe
from worker.gallery.lock import writer_lock
from worker.gallery.tiles import TileRepository
from worker.localize.matching_verification import LocalFeatures

__all__ = ["Gallery", "GalleryError", "SearchHit"]


@dataclass(frozen=True)
class SearchHit:
    tile_id: str
    score: float
    metadata: dict[str, Any]


class Gallery:
    """Open with :meth:`open`; ``add``/``remove`` write through to disk and SQL immediately."""

    def __init__(self, directory: Path, tiles: TileRepository,
                 weights_dir: Path | None = None) -> None:
        self.dir = Path(directory)
        self.tiles = tiles
        # Fetched extractor weights (``geoloc weights fetch``).
        self.weights_dir = weights_dir
        self.manifest: dict[str, Any] = {}
        self._live = LiveIndex(self.dir)
        self._vectors = VectorFile(self.dir)
        self._local = LocalFeatureStore(self.dir)
        self._row_of: dict[str, int] = {}
        self._tile_of: dict[int, str] = {}
        self._load()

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

    @property
    def index(self) -> Any:
        """The live FAISS index (None while the gallery is empty)."""
        return self._live.index

    # -- loading ------------------------------------------------------------------------------
    def _load(self) -> None:
        rows = self.tiles.rows()
        self._row_of = {t: r for t, r in rows}
        self._tile_of = {r: t for t, r in rows}
        self.manifest = read_manifest(self.dir)
        if not self.manifest and rows:
            raise GalleryError(
                f"the database lists {len(rows)} gallery tiles but {self.dir / 'manifest.json'} "
                "is missing: the gallery directory does not belong to this database"
            )
        if not self.manifest:
            return
        if not rows and self.manifest.get("count", 0) > 0:
            raise GalleryError(
                f"{self.dir} holds {self.manifest['count']} tiles but the database lists none: "
                "is GEOLOC_DATABASE_URL the database this gallery was indexed into?"
            )
        if not self._live.load(self.params, len(rows)):
            self._rebuild()  # a crash between the row commit and the index write, or no file

    def _read_rows(self, rows: np.ndarray) -> np.ndarray:
        return self._vectors.rows(rows, self.dim or 0)[:]

    def _rebuild(self, params: IndexParams | None = None) -> None:
        rows = np.array(sorted(self._tile_of), dtype=np.int64)
        params = params or choose_params(len(rows), self.dim or 0)
        self._live.rebuild(self._vectors.rows(rows, self.dim or 0), rows, params)
        self.manifest["index"] = params.to_json()
        self.manifest["trained_n"] = len(rows)
        self._write_index()

    def _write_index(self, persist_index: bool = True) -> None:
        """Write the manifest (cheap) and, unless deferred, the index file (large: ~D*4 bytes
        per tile). A deferred or lost index file is rebuilt from ``vectors.f32`` on open."""
        if persist_index:
            self._live.save()
        self.manifest.update(count=len(self), version=MANIFEST_VERSION)
        self.manifest["index_kind"] = self.manifest["index"]["kind"]
        self.manifest["generation"] = self.manifest.get("generation", 0) + 1
        write_manifest(self.dir, self.manifest)

    def flush(self) -> None:
        """Persist the index after ``add(..., persist_index=False)`` calls."""
        with self._locked():
            if self.index is not None:
                self._write_index()

    @contextmanager
    def _locked(self) -> Iterator[None]:
        with writer_lock(self.dir):
            # Another writer may have changed things since we loaded: start from disk.
            if manifest_generation(self.dir) != (
                self.manifest.get("generation", 0) if self.manifest else None
            ):
                self._load()
            yield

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
        state = read_extractor_state(self.dir)
        if state is not None:
            ext.load_state(state)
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
                    write_extractor_state(self.dir, state)
            rows = self._vectors.append(vectors)
            self.tiles.add(tiles, [int(r) for r in rows], extractor.id)
            for t, r in zip(ids, rows, strict=True):
                self._row_of[t], self._tile_of[int(r)] = int(r), t
            self._update_index(vectors, rows, persist_index)
        return len(tiles)

    def _update_index(self, vectors: np.ndarray, rows: np.ndarray, persist: bool) -> None:
        rebuild = self._live.rebuild_params(self.params, len(self), self.dim or 0,
                                            self.manifest.get("trained_n", 0))
        if rebuild is not None:
            self._rebuild(rebuild)
            return
        self._live.add(vectors, rows)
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
            self.tiles.remove(tile_ids)
            for t, r in zip(tile_ids, rows, strict=True):
                del self._row_of[t], self._tile_of[int(r)]
            if self._live.remove(self.params, rows):
                self._write_index()
            else:
                self._rebuild()  # HNSW cannot delete
            self._local.discard([int(r) for r in rows])
        return len(tile_ids)

    def add_tile_features(self, recipe: TileRecipe, images: dict[str, np.ndarray]) -> int:
        """Store the local features of indexed tiles (tile_id -> full RGB image) by
        ``recipe``; returns how many. Tiles not in the gallery are an error."""
        rows = self._rows(list(images))
        for (_, rgb), row in zip(images.items(), rows, strict=True):
            self._local.write(recipe, int(row), recipe.extract(rgb))
        return len(rows)

    def has_tile_features(self, tile_id: str, recipe: TileRecipe) -> bool:
        return self._local.has(recipe, self._row_of[tile_id])

    def tile_features(self, tile_id: str, recipe: TileRecipe) -> LocalFeatures | None:
        """The features made at index time by ``recipe``; None when there are none."""
        return self._local.read(recipe, int(self._rows([tile_id])[0]))

    def feature_recipes(self) -> list[dict[str, Any]]:
        return self._local.recipes()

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
        return self.tiles.metadata_by_row(rows) if rows else {}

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

    def all_metadata(self) -> dict[str, dict[str, Any]]:
        """tile_id -> metadata of every tile, in one read."""
        by_row = self._metadata_by_row(set(self._row_of.values()))
        return {t: by_row[r] for t, r in self._row_of.items() if r in by_row}

    def image_path(self, tile_id: str) -> Path:
        """The tile's image file (for local-feature verification of candidates): where it was
        indexed from, or the copy a fetched gallery snapshot holds (``tiles/<row><suffix>``)."""
        source = Path(self.metadata(tile_id)["source_path"])
        copy = self.dir / TILES_DIR / f"{self._row_of[tile_id]}{source.suffix}"
        return source if source.is_file() or not copy.is_file() else copy

