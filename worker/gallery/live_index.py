"""The FAISS index's lifecycle beside the vectors: loaded, rebuilt, grown, shrunk, persisted.

The index is derived data: ``vectors.f32`` and the tile rows are the truth, so a missing or
stale ``index.faiss`` (a crash between the row commit and the index write) is rebuilt from
them. How an index is built and searched lives in :mod:`worker.gallery.index`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import faiss
import numpy as np

from worker.gallery.files import INDEX, atomic_replace
from worker.gallery.index import (
    IndexParams,
    build_index,
    choose_params,
    outgrown,
    remove_ids,
    set_search_params,
)


class LiveIndex:
    """The index over the live rows; the gallery's manifest records its parameters
    (``index``) and the row count it was trained on (``trained_n``)."""

    def __init__(self, directory: Path) -> None:
        self.path = Path(directory) / INDEX
        self.index: faiss.Index | None = None

    def load(self, params: IndexParams | None, n_rows: int) -> bool:
        """Read ``index.faiss``; False when it is missing or does not hold ``n_rows`` rows
        (then :meth:`rebuild`)."""
        self.index = None
        if self.path.is_file():
            self.index = faiss.read_index(str(self.path))
            set_search_params(self.index, params)  # type: ignore[arg-type]
        return self.index is not None and self.index.ntotal == n_rows

    def rebuild(self, vectors: Any, rows: np.ndarray, params: IndexParams) -> None:
        """A fresh index over ``vectors`` (read in chunks: never all N x D in memory)."""
        self.index = build_index(vectors, rows, params)

    def rebuild_params(self, have: IndexParams | None, n: int, dim: int,
                       trained_n: int) -> IndexParams | None:
        """The parameters to rebuild with when the kind changes or a trained index (IVF, PQ)
        has outgrown its training; None when adding in place will do."""
        want = choose_params(n, dim)
        if (self.index is None or have is None or want.kind != have.kind
                or outgrown(have, n, trained_n)):
            return want
        return None

    def add(self, vectors: np.ndarray, rows: np.ndarray) -> None:
        assert self.index is not None
        self.index.add_with_ids(vectors, rows)

    def remove(self, params: IndexParams | None, rows: np.ndarray) -> bool:
        """Drop ``rows`` in place; False when the kind cannot delete (HNSW: rebuild)."""
        if self.index is None or params is None or params.kind == "hnsw":
            return False
        remove_ids(self.index, params, rows)
        return True

    def save(self) -> None:
        """Streamed by faiss through the atomic replace: no in-memory copy of a large index."""
        assert self.index is not None
        index = self.index
        atomic_replace(self.path, lambda tmp: faiss.write_index(index, str(tmp)))
