"""The approximate gallery index (``kind="pq"``): PCA + 4-bit PQ fast-scan + exact re-ranking."""

from __future__ import annotations

import faiss
import numpy as np
import pytest

import worker.gallery.index as index_mod
from worker.gallery.index import IndexParams, build_index, choose_params, remove_ids, search


def _lowrank(
    n: int, d: int, rank: int, nq: int, seed: int = 0, noise: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """bench/gallery.py's data model at small scale: a ``rank``-dim Gaussian mapped to ``d``
    dims plus isotropic noise, unit norm; queries are noisy copies of gallery vectors."""
    rng = np.random.default_rng(seed)
    basis = rng.normal(size=(rank, d))
    x = rng.normal(size=(n, rank)) @ basis
    x += noise * np.sqrt(rank / d) * np.linalg.norm(basis, axis=1).mean() * rng.normal(size=(n, d))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    q = x[rng.choice(n, nq, replace=False)] + 0.03 * rng.normal(size=(nq, d))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return x.astype(np.float32), q.astype(np.float32)


def _exact(x: np.ndarray, q: np.ndarray, k: int) -> np.ndarray:
    return np.argsort(-(q @ x.T), axis=1)[:, :k]


def _recall(found: np.ndarray, truth: np.ndarray) -> float:
    return float(
        np.mean([len(set(f) & set(t)) / len(t) for f, t in zip(found, truth, strict=True)])
    )


@pytest.fixture(scope="module")
def data() -> tuple[np.ndarray, np.ndarray]:
    return _lowrank(20_000, 96, 24, 100)


@pytest.fixture(scope="module")
def built(data: tuple[np.ndarray, np.ndarray]) -> tuple[faiss.Index, IndexParams]:
    x, _ = data
    params = choose_params(len(x), x.shape[1], "pq")
    return build_index(x, np.arange(len(x), dtype=np.int64) * 3 + 1, params), params


def test_choose_params_picks_pq_above_the_exact_threshold() -> None:
    assert choose_params(10_000, 768).kind == "flat"  # 7.7M floats: exact
    p = choose_params(1_000_000, 768)
    assert (p.kind, p.pca_dim, p.pq_m, p.k_factor, p.refine_dim) == ("pq", 128, 64, 100, 768)
    wide = choose_params(100_000, 8192)  # the offline extractor: re-ranked in 768 PCA dims
    assert (wide.kind, wide.refine_dim, wide.pca_dim) == ("pq", 768, 128)
    small = choose_params(50_000, 16, "pq")
    assert (small.refine_dim, small.pca_dim, small.pq_m) == (16, 16, 8)


def test_params_from_manifests_of_the_previous_code() -> None:
    old = {  # written by the HNSW default before the "pq" kind existed
        "kind": "hnsw", "nlist": 0, "nprobe": 0, "m": 32, "ef_construction": 40,
        "ef_search": 256, "pca_dim": 128, "k_factor": 8,
    }  # fmt: skip
    p = IndexParams.from_json({**old, "some_future_field": 1})
    assert p == IndexParams("hnsw", m=32, ef_construction=40, ef_search=256, k_factor=8)
    assert (p.pq_m, p.refine_dim) == (0, 0)
    new = choose_params(100_000, 768)
    assert IndexParams.from_json(new.to_json()) == new


def test_recall_against_exact(built: tuple[faiss.Index, IndexParams], data: tuple) -> None:
    index, params = built
    x, q = data
    truth = _exact(x, q, 10) * 3 + 1
    scores, found = search(index, params, q, 10)
    assert _recall(found, truth) >= 0.95
    # Scores are the exact inner products of the re-ranking, best first.
    np.testing.assert_allclose(
        scores, np.einsum("qd,qkd->qk", q, x[(found - 1) // 3]), rtol=0, atol=1e-5
    )
    assert (np.diff(scores, axis=1) <= 1e-6).all()
    # Without the re-ranking depth the PQ codes alone are far from exact: the bound can fail.
    _, shallow = search(index, IndexParams.from_json({**params.to_json(), "k_factor": 1}), q, 10)
    assert _recall(shallow, truth) < 0.9


def test_recall_with_a_shared_mean(data: tuple[np.ndarray, np.ndarray]) -> None:
    """Real descriptors share a mean direction; the PQ codes' error must not scale with it
    (inner products of uncentred PCA projections: recall@10 0.947 here, 0.68 at 100k x 256)."""
    x, _ = data
    rng = np.random.default_rng(6)
    mean = rng.normal(size=x.shape[1])
    x = np.sqrt(0.1) * x + np.sqrt(0.9) * mean / np.linalg.norm(mean)
    x = (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)
    q = x[rng.choice(len(x), 100, replace=False)] + 0.03 * rng.normal(size=(100, x.shape[1]))
    q = (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)
    params = choose_params(len(x), x.shape[1], "pq")
    index = build_index(x, np.arange(len(x)), params)
    assert _recall(search(index, params, q, 10)[1], _exact(x, q, 10)) >= 0.98


def test_persist_reload_add_remove(built: tuple[faiss.Index, IndexParams], data: tuple) -> None:
    x, q = data
    index, params = built
    index = faiss.deserialize_index(faiss.serialize_index(index))
    index_mod.set_search_params(index, params)  # k_factor is not serialised by faiss
    assert index_mod._refine_of(index).k_factor == params.k_factor
    _, before = search(index, params, q, 10)
    np.testing.assert_array_equal(before, search(*built, q, 10)[1])

    # Incremental add, no retraining: the new vectors are found under their ids.
    extra, _ = _lowrank(500, 96, 24, 1, seed=5)
    index.add_with_ids(extra, np.arange(10**6, 10**6 + 500))
    assert index.ntotal == len(x) + 500
    assert (search(index, params, extra[:50], 1)[1][:, 0] == np.arange(10**6, 10**6 + 50)).all()

    # Remove in place: gone from results, the rest still found; adding afterwards still works
    # (the faiss fast-scan remove_ids + add bug that remove_ids works around).
    gone = np.array([1, 4, 7, 10**6 + 3, 999_999_999])  # the last one is not held
    assert remove_ids(index, params, gone) == 4
    assert index.ntotal == len(x) + 500 - 4
    _, after = search(index, params, np.concatenate([x[:3], extra[3:4], q]), 10)
    assert not np.isin(after, gone).any()
    keep = np.ones(len(x), bool)
    keep[:3] = False
    truth = np.flatnonzero(keep)[_exact(x[keep], q, 10)] * 3 + 1
    assert _recall(after[4:], truth) >= 0.95
    for n_removed in (1, 32):
        remove_ids(index, params, np.arange(10**6 + 100, 10**6 + 100 + n_removed))
        new, _ = _lowrank(3, 96, 24, 1, seed=10 + n_removed)
        ids = np.arange(3) + 2 * 10**6 + 10 * n_removed
        index.add_with_ids(new, ids)
        assert (search(index, params, new, 1)[1][:, 0] == ids).all()


def test_wide_vectors_are_projected_inside_the_index(monkeypatch: pytest.MonkeyPatch) -> None:
    """Vectors wider than REFINE_MAX_DIM (the offline extractor's 8192) are re-ranked in an
    uncentred PCA projection held by the index, found by randomized subspace iteration: exact
    up to the energy the projection leaves out (here little: rank-12 data, weak noise)."""
    monkeypatch.setattr(index_mod, "REFINE_MAX_DIM", 48)
    monkeypatch.setattr(index_mod, "EIGH_MAX_DIM", 32)
    x, q = _lowrank(5000, 128, 12, 50, seed=2, noise=0.1)
    x += 0.2  # descriptors share a mean (84% of their energy)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    q = x[:50] + 0.02 * np.random.default_rng(3).normal(size=(50, 128)).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    params = choose_params(len(x), 128, "pq")
    assert (params.refine_dim, params.pca_dim) == (48, 48)
    index = build_index(x, np.arange(len(x)), params)
    refine = index_mod._refine_of(index)
    assert refine.refine_index.d == 48 and index.d == 128  # holds 48-d, not 128-d vectors
    scores, found = search(index, params, q, 10)
    assert _recall(found, _exact(x, q, 10)) >= 0.9
    assert (found[:, 0] == np.arange(50)).all()
    np.testing.assert_allclose(scores[:, 0], np.sum(q * x[:50], axis=1), atol=0.02)
    index = faiss.deserialize_index(faiss.serialize_index(index))
    index_mod.set_search_params(index, params)
    assert remove_ids(index, params, np.arange(10)) == 10 and index.ntotal == len(x) - 10
    assert (search(index, params, q[10:20], 1)[1][:, 0] == np.arange(10, 20)).all()
    assert not np.isin(search(index, params, q[:10], 10)[1], np.arange(10)).any()


def test_large_k_is_capped_and_small_index_pads() -> None:
    x, q = _lowrank(1000, 32, 8, 5, seed=4)
    params = choose_params(len(x), 32, "pq")
    index = build_index(x, np.arange(len(x)), params)
    _, found = search(index, params, q, 1000)  # 40 000 candidates asked, 1000 held
    assert found.shape == (5, 1000) and (found >= 0).all()
    assert len(set(found[0])) == 1000
    with pytest.raises(ValueError, match="needs >= 624 vectors"):
        build_index(x[:100], np.arange(100), params)
