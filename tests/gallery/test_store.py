from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import worker.gallery.index as index_mod
from service.config import Settings
from service.db import upgrade_database
from service.jobs.gallery import open_gallery
from worker.features.base import FeatureExtractor, l2_normalise
from worker.gallery.files import GalleryError
from worker.gallery.ingest import TileRecord


class RandomProjection(FeatureExtractor):
    """A deterministic toy extractor: a fixed random projection of the mean colour grid."""

    def __init__(self, seed: int = 0, dim: int = 16) -> None:
        super().__init__("cpu")
        self.name = f"toy{seed}"
        self._dim = dim
        self._w = np.random.default_rng(seed).normal(size=(12, dim)).astype(np.float32)

    @property
    def dim(self) -> int:
        return self._dim

    @property
    def id(self) -> str:
        return f"{self.name}:{self._dim}"

    def _extract(self, images: list[np.ndarray]) -> np.ndarray:
        feats = [
            im.reshape(2, im.shape[0] // 2, 2, im.shape[1] // 2, 3).mean((1, 3)) for im in images
        ]
        return np.stack([f.ravel() for f in feats]) @ self._w


def _tiles(n: int, start: int = 0) -> list[TileRecord]:
    return [
        TileRecord(f"t{i:05d}", Path(f"/data/t{i}.jpg"), lat=1.0 * i, lon=2.0, extent_m=100.0)
        for i in range(start, start + n)
    ]


def _vectors(n: int, d: int = 16, seed: int = 0) -> np.ndarray:
    return l2_normalise(np.random.default_rng(seed).normal(size=(n, d)))


def _open(data_dir: Path, db: str):  # type: ignore[no-untyped-def]
    return open_gallery(Settings(data_dir=data_dir, database_url=db))


@pytest.fixture
def db(tmp_path: Path) -> str:
    url = f"sqlite:///{tmp_path / 'g.sqlite3'}"
    upgrade_database(url)
    return url


def test_add_search_persist_reload(tmp_path: Path, db: str) -> None:
    g = _open(tmp_path, db)
    ext = RandomProjection()
    vecs = _vectors(50)
    g.add(_tiles(50), vecs, ext)
    assert len(g) == 50 and g.params is not None and g.params.kind == "flat"
    hits = g.search(vecs[[3, 17]] + 0.01, k=5)
    assert [h[0].tile_id for h in hits] == ["t00003", "t00017"]
    assert hits[0][0].score == pytest.approx(float(vecs[3] @ (vecs[3] + 0.01)), abs=1e-4)
    assert hits[0][0].metadata["lat"] == 3.0 and len(hits[0]) == 5
    assert all(a.score >= b.score for a, b in zip(hits[0], hits[0][1:], strict=False))
    g.add(_tiles(10, start=50), _vectors(10, seed=1), ext)  # incremental

    again = _open(tmp_path, db)
    assert len(again) == 60 and again.extractor_id == ext.id and again.dim == 16
    np.testing.assert_array_equal(again.vectors_of(["t00017", "t00055"])[0], vecs[17])
    assert again.image_path("t00004") == Path("/data/t4.jpg")
    assert again.search(vecs[8], k=1)[0][0].tile_id == "t00008"
    with pytest.raises(KeyError, match="nope"):
        again.vectors_of(["nope"])
    every = again.all_metadata()
    assert len(every) == 60 and every["t00042"]["lat"] == 42.0
    assert every["t00042"] == again.metadata("t00042")


def test_mixed_extractors_are_refused(tmp_path: Path, db: str) -> None:
    g = _open(tmp_path, db)
    g.add(_tiles(3), _vectors(3), RandomProjection(0))
    with pytest.raises(GalleryError, match="refusing vectors of 'toy1'"):
        g.add(_tiles(3, start=3), _vectors(3), RandomProjection(1))
    with pytest.raises(GalleryError, match="already indexed: t00000"):
        g.add(_tiles(1), _vectors(1), RandomProjection(0))
    assert len(_open(tmp_path, db)) == 3


def test_remove_and_recover_lost_index(tmp_path: Path, db: str) -> None:
    g = _open(tmp_path, db)
    vecs = _vectors(20)
    g.add(_tiles(20), vecs, RandomProjection())
    assert g.remove(["t00005", "t00006"]) == 2
    assert "t00005" not in g and len(g) == 18
    assert g.search(vecs[5], k=1)[0][0].tile_id != "t00005"
    with pytest.raises(GalleryError, match="not in the gallery"):
        g.remove(["t00005"])
    (tmp_path / "gallery" / "index.faiss").unlink()  # e.g. a crash before the index was written
    g2 = _open(tmp_path, db)
    assert len(g2) == 18 and g2.index is not None and g2.index.ntotal == 18
    assert g2.search(vecs[7], k=1)[0][0].tile_id == "t00007"
    # A deferred index write (bulk ingest) that never got flushed: rows and vectors suffice.
    g2.add(_tiles(3, start=100), _vectors(3, seed=5), RandomProjection(), persist_index=False)
    g3 = _open(tmp_path, db)
    assert len(g3) == 21 and g3.index is not None and g3.index.ntotal == 21
    assert g3.search(_vectors(3, seed=5)[2], k=1)[0][0].tile_id == "t00102"


@pytest.mark.parametrize(("kind", "pca"), [("pq", 0), ("hnsw", 0), ("hnsw", 8), ("ivf", 0)])
def test_approximate_index_above_threshold(
    tmp_path: Path, db: str, monkeypatch: pytest.MonkeyPatch, kind: str, pca: int
) -> None:
    monkeypatch.setattr(index_mod, "EXACT_MAX_FLOATS", 500 * 16)
    monkeypatch.setattr(index_mod, "APPROX_KIND", kind)
    monkeypatch.setattr(index_mod, "HNSW_PCA_DIM", pca)
    g = _open(tmp_path, db)
    # Clustered data (like real descriptors), queries are slightly perturbed gallery vectors.
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(40, 16))
    vecs = l2_normalise(centres[rng.integers(0, 40, 2000)] + 0.3 * rng.normal(size=(2000, 16)))
    g.add(_tiles(2000), vecs, RandomProjection())
    assert g.params is not None and g.params.kind == kind
    if pca or kind == "pq":  # codes or graph over PCA vectors, exact re-ranking with the full ones
        assert isinstance(
            index_mod.faiss.downcast_index(g.index.index), index_mod.faiss.IndexRefine
        )
    q = l2_normalise(vecs[:200] + 0.02 * rng.normal(size=(200, 16)))
    top1 = [h[0].tile_id for h in g.search(q, k=1)]
    assert np.mean([t == f"t{i:05d}" for i, t in enumerate(top1)]) >= 0.95
    reopened = _open(tmp_path, db)
    assert reopened.params == g.params
    assert [h[0].tile_id for h in reopened.search(q[:20], k=1)] == top1[:20]
    reopened.remove(["t00001"])  # HNSW rebuilds, IVF and PQ delete in place
    assert len(reopened) == 1999 and reopened.index.ntotal == 1999
    assert reopened.search(vecs[1], k=1)[0][0].tile_id != "t00001"
    reopened.add(_tiles(1, start=5000), vecs[1:2], RandomProjection())  # after a removal
    assert reopened.search(vecs[1], k=1)[0][0].tile_id == "t05000"


def test_pq_gallery_adds_incrementally_and_migrates_old_hnsw(
    tmp_path: Path, db: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(index_mod, "EXACT_MAX_FLOATS", 500 * 16)
    rng = np.random.default_rng(1)
    centres = rng.normal(size=(40, 16))
    vecs = l2_normalise(centres[rng.integers(0, 40, 3000)] + 0.3 * rng.normal(size=(3000, 16)))
    # A gallery indexed by the previous default (HNSW over PCA vectors) keeps working ...
    monkeypatch.setattr(index_mod, "APPROX_KIND", "hnsw")
    monkeypatch.setattr(index_mod, "HNSW_PCA_DIM", 8)
    _open(tmp_path, db).add(_tiles(1000), vecs[:1000], RandomProjection())
    monkeypatch.setattr(index_mod, "APPROX_KIND", "pq")
    old = _open(tmp_path, db)
    assert old.params is not None and old.params.kind == "hnsw"
    assert old.search(vecs[5], k=1)[0][0].tile_id == "t00005"
    # ... and switches to the PQ index on its next add.
    old.add(_tiles(1000, start=1000), vecs[1000:2000], RandomProjection())
    g = _open(tmp_path, db)
    assert g.params is not None and g.params.kind == "pq" and g.manifest["trained_n"] == 2000
    # Adds within RETRAIN_GROWTH x the training size go into the trained index as they are.
    before = g.index
    g.add(_tiles(1000, start=2000), vecs[2000:], RandomProjection())
    assert g.index is before and g.index.ntotal == 3000 and g.manifest["trained_n"] == 2000
    q = l2_normalise(vecs[::30] + 0.02 * rng.normal(size=(100, 16)))
    top1 = [h[0].tile_id for h in _open(tmp_path, db).search(q, k=1)]
    assert (
        np.mean([t == f"t{i:05d}" for i, t in zip(range(0, 3000, 30), top1, strict=True)]) >= 0.95
    )


def test_wrong_database_is_detected(tmp_path: Path, db: str) -> None:
    _open(tmp_path, db).add(_tiles(2), _vectors(2), RandomProjection())
    other = f"sqlite:///{tmp_path / 'other.sqlite3'}"
    upgrade_database(other)
    with pytest.raises(GalleryError, match="database lists none"):
        _open(tmp_path, other)
