"""FAISS inner-product index over unit vectors (cosine), with ids = vector rows.

Exact search (``IndexFlatIP``) while a query scans at most ``EXACT_MAX_FLOATS`` floats. Above
that (``APPROX_KIND = "pq"``) a compressed exhaustive scan whose candidates are re-ranked
exactly:

1. PCA to ``pca_dim`` = 128 dimensions plus a random rotation (spreads the variance evenly
   over the sub-quantizers: recall as with OPQ, at no training cost);
2. 4-bit product quantization, ``pq_m`` = 64 sub-quantizers of 2 dimensions (32 bytes per
   vector), scanned exhaustively with faiss' SIMD fast-scan kernels (``IndexPQFastScan``),
   ranking candidates by L2 distance between the (centred) projections: descriptors share a
   mean direction, and there inner products of projections rank badly, while L2 between
   centred projections is translation invariant and, for unit vectors, orders as the inner
   product does up to the energy the projection leaves out;
3. exact inner-product re-ranking of ``k * k_factor`` candidates (at most
   ``max(RERANK_MAX, k)``) with the full vectors (``IndexRefineFlat``).

Vectors wider than ``REFINE_MAX_DIM`` are first projected inside the index by an uncentred PCA
(top eigenvectors of E[x xᵀ], so projections keep inner products; randomized subspace iteration
above ``EIGH_MAX_DIM``), so it never holds N x D floats of wide descriptors; re-ranking then
scores the projections. ``build_index`` reads its input in chunks of ``ADD_CHUNK`` rows (the
gallery passes ``vectors.f32`` memory-mapped). Vectors are added incrementally without
retraining (the gallery retrains once it has grown ``RETRAIN_GROWTH`` times past its training);
removal is in place and re-encodes the codes of the vectors left.

Recall, latency, build time and memory per size, and the alternatives this was chosen over
(IVF-Flat, IVF + PQ, HNSW, inner-product PQ), are measured by ``bench/gallery.py search``:
bench/README.md, "Gallery search".

The other kinds stay available (``choose_params(n, d, kind)``) and readable from older
manifests: ``"ivf"`` (IVF-Flat) and ``"hnsw"`` (HNSW cannot delete, so ``remove`` rebuilds
it); a gallery with an older kind switches to ``"pq"`` on its next add. Every kind stores
explicit ids so removed rows leave holes instead of renumbering.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

import faiss
import numpy as np

IndexKind = Literal["flat", "ivf", "hnsw", "pq"]

# What these values cost and buy (latency, recall, build time) is in bench/README.md.

EXACT_MAX_FLOATS = 1 << 24  # n * d; 16M floats = 64 MB scanned per query
APPROX_KIND: IndexKind = "pq"
ADD_CHUNK = 65_536  # rows converted and added at a time (a memory map is read in pieces)
RETRAIN_GROWTH = 4  # store.py rebuilds a trained kind (ivf, pq) once it holds 4x its training

PQ_PCA_DIM = 128  # dimensions the PQ codes are computed in
PQ_M = 64  # 4-bit sub-quantizers: 2 dims each, 32 bytes per vector
PQ_K_FACTOR = 100  # k * this candidates re-ranked exactly (1000 for k = 10)
RERANK_MAX = 2000  # ... but at most this many
REFINE_MAX_DIM = 768  # wider vectors are re-ranked in a PCA projection to this many dims
PCA_TRAIN_FLOPS = 1.1e12  # n_train * d * d for the second-moment matrix
EIGH_MAX_DIM = 2048  # eigendecomposition up to this, randomized above

IVF_TRAIN_PER_LIST = 64  # training sample = nlist * this (faiss warns below 39)
IVF_PROBE_FRACTION = 1 / 32
HNSW_M, HNSW_EF_CONSTRUCTION, HNSW_EF_SEARCH = 32, 40, 256
HNSW_PCA_DIM = 128  # graph built in this many PCA dimensions (0: full vectors)
REFINE_K_FACTOR = 8  # HNSW: exact re-ranking of k * this graph candidates
PCA_TRAIN_MAX = 100_000


@dataclass(frozen=True)
class IndexParams:
    kind: IndexKind
    nlist: int = 0  # IVF
    nprobe: int = 0
    m: int = HNSW_M  # HNSW
    ef_construction: int = HNSW_EF_CONSTRUCTION
    ef_search: int = HNSW_EF_SEARCH
    pca_dim: int = HNSW_PCA_DIM  # HNSW, PQ
    k_factor: int = REFINE_K_FACTOR  # HNSW, PQ
    pq_m: int = 0  # PQ: sub-quantizers
    refine_dim: int = 0  # PQ: dims of the re-ranking vectors (0 or d: the vectors themselves)

    def to_json(self) -> dict[str, object]:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> IndexParams:
        return cls(**{k: v for k, v in d.items() if k in {f.name for f in fields(cls)}})


def choose_params(n: int, d: int, kind: IndexKind | None = None) -> IndexParams:
    """Index kind and parameters for ``n`` vectors of dimension ``d`` (``kind`` forces one)."""
    kind = kind or ("flat" if n * d <= EXACT_MAX_FLOATS else APPROX_KIND)
    if kind == "pq":  # module settings read at call time (tests and benches vary them)
        refine_dim = min(d, REFINE_MAX_DIM)
        pq_m = max(1, min(PQ_M, refine_dim // 2))
        pca_dim = min(PQ_PCA_DIM, refine_dim) // pq_m * pq_m
        return IndexParams(
            "pq", pca_dim=pca_dim, pq_m=pq_m, k_factor=PQ_K_FACTOR, refine_dim=refine_dim
        )
    if kind == "ivf":
        # ~sqrt(n) lists, a power of two: k-means training on 2 cores stays about a minute at
        # 1M x 768 (4 sqrt(n) lists would cost 16x that for little latency gain).
        nlist = 2 ** max(4, round(math.log2(math.sqrt(max(n, 1)))))
        return IndexParams("ivf", nlist, max(1, round(nlist * IVF_PROBE_FRACTION)))
    if kind == "hnsw":
        return IndexParams(
            "hnsw",
            m=HNSW_M,
            ef_construction=HNSW_EF_CONSTRUCTION,
            ef_search=HNSW_EF_SEARCH,
            pca_dim=HNSW_PCA_DIM,
            k_factor=REFINE_K_FACTOR,
        )
    return IndexParams(kind)


def outgrown(params: IndexParams, n: int, trained_n: int) -> bool:
    """Whether an index trained on ``trained_n`` vectors should be retrained for ``n``."""
    return params.kind in ("ivf", "pq") and n > RETRAIN_GROWTH * trained_n


def _sample(vectors: Any, n_max: int) -> np.ndarray:
    """A deterministic training sample (a rebuild gives the same index), as float32."""
    n = len(vectors)
    rows = np.sort(np.random.default_rng(0).choice(n, min(n, n_max), replace=False))
    return np.ascontiguousarray(vectors[rows], dtype=np.float32)


def _add(index: faiss.Index, vectors: Any, ids: np.ndarray) -> None:
    for i in range(0, len(vectors), ADD_CHUNK):
        chunk = np.ascontiguousarray(vectors[i : i + ADD_CHUNK], dtype=np.float32)
        index.add_with_ids(chunk, ids[i : i + ADD_CHUNK])


def build_index(vectors: Any, ids: np.ndarray, params: IndexParams) -> faiss.Index:
    """A new index holding ``vectors`` [N, D] (float32, unit norm; an array or a memory map,
    read in chunks) under ``ids`` [N] (int64)."""
    ids = np.ascontiguousarray(ids, dtype=np.int64)
    d = vectors.shape[1]
    if params.kind == "flat":
        index: faiss.Index = faiss.IndexIDMap2(faiss.IndexFlatIP(d))
    elif params.kind == "pq":
        index = _build_pq(vectors, d, params)
    elif params.kind == "hnsw":
        use_pca = 0 < params.pca_dim < d and len(vectors) >= 4 * params.pca_dim
        hnsw = faiss.IndexHNSWFlat(
            params.pca_dim if use_pca else d, params.m, faiss.METRIC_INNER_PRODUCT
        )
        hnsw.hnsw.efConstruction = params.ef_construction
        hnsw.hnsw.efSearch = params.ef_search
        if use_pca:
            pca = faiss.PCAMatrix(d, params.pca_dim)
            pre = faiss.IndexPreTransform(pca, hnsw)
            refine = faiss.IndexRefineFlat(pre)  # keeps the full vectors for re-ranking
            refine.k_factor = params.k_factor
            refine.train(_sample(vectors, PCA_TRAIN_MAX))
            index = faiss.IndexIDMap2(refine)
        else:
            index = faiss.IndexIDMap2(hnsw)
    else:
        quantizer = faiss.IndexFlatIP(d)
        ivf = faiss.IndexIVFFlat(quantizer, d, params.nlist, faiss.METRIC_INNER_PRODUCT)
        if len(vectors) < params.nlist:
            raise ValueError(f"IVF with {params.nlist} lists needs >= {params.nlist} vectors")
        ivf.train(_sample(vectors, params.nlist * IVF_TRAIN_PER_LIST))
        ivf.nprobe = params.nprobe
        index = ivf
    _add(index, vectors, ids)
    return index


def _top_eigenvectors(x: np.ndarray, r: int) -> np.ndarray:
    """[D, r]: the top-``r`` eigenvectors of the uncentred second moment xᵀx of ``x`` [n, D]:
    the r-dimensional subspace that keeps the most of the vectors' energy, so inner products
    of the projections approximate those of the vectors (a centred PCA's offset would add a
    per-vector term to every inner product)."""
    d = x.shape[1]
    c = np.zeros((d, d), np.float64)
    for i in range(0, len(x), 16_384):
        c += x[i : i + 16_384].T @ x[i : i + 16_384]
    if d <= EIGH_MAX_DIM:
        return np.linalg.eigh(c)[1][:, ::-1][:, :r].astype(np.float32)
    # Wide vectors: a full eigendecomposition of 8192 x 8192 takes minutes on one core;
    # randomized subspace iteration finds the top-r subspace in seconds.
    c32 = c.astype(np.float32)
    q = np.linalg.qr(c32 @ np.random.default_rng(0).standard_normal((d, r + 64), np.float32))[0]
    for _ in range(3):
        q = np.linalg.qr(c32 @ q)[0]
    w, v = np.linalg.eigh((q.T @ c32 @ q).astype(np.float64))
    return (q @ v[:, ::-1][:, :r].astype(np.float32)).astype(np.float32)


def _linear(a: np.ndarray) -> faiss.LinearTransform:
    """y = a x as a faiss transform (``a`` [d_out, d_in], no bias)."""
    lt = faiss.LinearTransform(a.shape[1], a.shape[0], False)
    faiss.copy_array_to_vector(np.ascontiguousarray(a, dtype=np.float32).ravel(), lt.A)
    lt.is_trained = True
    return lt


def _build_pq(vectors: Any, d: int, params: IndexParams) -> faiss.Index:
    """IDMap2([PreTransform(uncentred PCA to refine_dim)], RefineFlat_IP(PreTransform(PCA +
    rotation to pca_dim, PQFastScan_L2))): the structure :func:`_refine_of` walks."""
    p, rd = params.pca_dim, params.refine_dim or d
    if not (0 < p <= rd <= d) or p % params.pq_m:
        raise ValueError(f"bad PQ shape: {d} -> {rd} -> {p} dims in {params.pq_m} parts")
    if len(vectors) < 16 * 39:  # 16 centroids per sub-quantizer; faiss warns below 39 each
        raise ValueError(f"a PQ index needs >= {16 * 39} vectors to train, got {len(vectors)}")
    n_train = int(min(PCA_TRAIN_MAX, max(4 * rd, PCA_TRAIN_FLOPS // (d * d))))
    sample = _sample(vectors, n_train)
    outer = None
    if rd < d:
        outer = _linear(_top_eigenvectors(sample, rd).T)  # [rd, d]
        sample = outer.apply(sample)
    # Candidates by L2 between centred PCA projections: translation invariant, so a mean that
    # all descriptors share does not swamp the PQ error (as it does for inner products of
    # uncentred or centred projections); for unit vectors it ranks as the inner product does.
    pca = faiss.PCAMatrix(rd, p, 0, True)  # random rotation: even variance per sub-quantizer
    pq = faiss.IndexPQFastScan(p, params.pq_m, 4, faiss.METRIC_INNER_PRODUCT)
    base = faiss.IndexPreTransform(pca, pq)
    refine = faiss.IndexRefineFlat(base)  # keeps the (rd-dim) vectors for exact re-ranking
    # IndexRefine wants one metric, but re-scores every candidate with its refine index and
    # sorts by its own metric (inner product): the coarse stage may rank by another one.
    pq.metric_type = base.metric_type = faiss.METRIC_L2
    base.train(sample)  # the PCA, then the PQ (k-means subsamples to 256 points per centroid)
    refine.is_trained = True
    refine.k_factor = params.k_factor
    return faiss.IndexIDMap2(faiss.IndexPreTransform(outer, refine) if outer else refine)


def _refine_of(index: faiss.Index) -> faiss.IndexRefine:
    inner = faiss.downcast_index(faiss.downcast_index(index).index)
    if isinstance(inner, faiss.IndexPreTransform):
        inner = faiss.downcast_index(inner.index)
    if not isinstance(inner, faiss.IndexRefine):
        raise TypeError(f"not a re-ranking index: {type(inner).__name__}")
    return inner


def set_search_params(index: faiss.Index, params: IndexParams) -> None:
    """Search-time knobs are not all serialised by faiss; set them after reading an index."""
    if params.kind == "ivf":
        faiss.extract_index_ivf(index).nprobe = params.nprobe
    elif params.kind == "pq":
        _refine_of(index).k_factor = params.k_factor
    elif params.kind == "hnsw":
        hnsw_of(index).hnsw.efSearch = params.ef_search
        inner = faiss.downcast_index(faiss.downcast_index(index).index)
        if isinstance(inner, faiss.IndexRefine):
            inner.k_factor = params.k_factor


def search(
    index: faiss.Index, params: IndexParams, q: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """``index.search(q, k)`` with the re-ranking depth of ``params`` for this ``k``:
    ``k * k_factor`` candidates, but at most ``max(RERANK_MAX, k)`` (large ``k``, as the
    prior filter's over-fetch asks for, would otherwise re-rank tens of thousands)."""
    q = np.ascontiguousarray(q, dtype=np.float32)
    if params.kind != "pq" or k < 1:
        return index.search(q, k)
    # No more candidates than vectors (the scan would pad with -1 labels).
    k_base = max(k, min(k * params.k_factor, max(RERANK_MAX, k), index.ntotal))
    sp: Any = faiss.IndexRefineSearchParameters(k_factor=k_base / k)
    if isinstance(faiss.downcast_index(faiss.downcast_index(index).index), faiss.IndexPreTransform):
        sp = faiss.SearchParametersPreTransform(index_params=sp)
    return index.search(q, k, params=sp)


def remove_ids(index: faiss.Index, params: IndexParams, ids: np.ndarray) -> int:
    """Remove ``ids`` in place (not ``hnsw``: rebuild that); returns how many were held."""
    ids = np.ascontiguousarray(ids, dtype=np.int64)
    if params.kind != "pq":
        return int(index.remove_ids(ids))
    # IndexRefine has no remove_ids: drop the positions from its re-ranking vectors, re-encode
    # the PQ codes from the vectors that are left (IndexPQFastScan.remove_ids compacts, but in
    # faiss 1.15.1 vectors added after it are lost), then drop the ids from the id map.
    idmap = faiss.downcast_index(index)
    id_map = faiss.vector_to_array(idmap.id_map)
    drop = np.isin(id_map, ids)
    if not drop.any():
        return 0
    refine = _refine_of(index)
    flat = faiss.downcast_index(refine.refine_index)
    flat.remove_ids(faiss.IDSelectorBatch(np.flatnonzero(drop).astype(np.int64)))
    left = faiss.rev_swig_ptr(flat.get_xb(), flat.ntotal * flat.d).reshape(flat.ntotal, flat.d)
    refine.base_index.reset()
    for i in range(0, len(left), ADD_CHUNK):
        refine.base_index.add(np.ascontiguousarray(left[i : i + ADD_CHUNK]))
    refine.ntotal = flat.ntotal
    outer = faiss.downcast_index(idmap.index)
    if isinstance(outer, faiss.IndexPreTransform):
        outer.ntotal = refine.ntotal
    faiss.copy_array_to_vector(id_map[~drop], idmap.id_map)
    idmap.ntotal = refine.ntotal
    idmap.construct_rev_map()
    return int(drop.sum())


def hnsw_of(index: faiss.Index) -> faiss.IndexHNSW:
    """The HNSW graph inside an index made by :func:`build_index` (``kind="hnsw"``)."""
    inner = faiss.downcast_index(faiss.downcast_index(index).index)
    if isinstance(inner, faiss.IndexRefine):
        inner = faiss.downcast_index(faiss.downcast_index(inner.base_index).index)
    return inner
