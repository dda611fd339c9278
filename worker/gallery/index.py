"""FAISS inner-product index over unit vectors (cosine), with ids = vector rows.

Exact search (``IndexFlatIP``) while a query scans at most ``EXACT_MAX_FLOATS`` floats (a few
ms on one core); above that an HNSW graph over PCA-reduced vectors whose candidates are
re-ranked with the exact full vectors (``PCA128,HNSW32,RFlat``). ``bench/gallery.py`` chose it
over IVF-Flat (whose recall@10 stays far below 0.95 at nprobe = nlist/16 on our test data) and
over HNSW on the full vectors (same recall, several times the build time on 2 cores: graph
construction cost grows with D). Measured recall@10 vs exact, 768-d, on 2 shared cores:
0.998 at 10k, 0.969 at 100k (1.1 ms/query), but only 0.78 at 1M (ef 256, build 620 s) on the
benchmark's pessimistic data: 1M tiles need a larger graph (M, efConstruction) than was built.
It adds vectors incrementally without retraining; HNSW cannot delete, so ``remove`` rebuilds
it. Every kind stores explicit ids so removed rows leave holes instead of renumbering.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

import faiss
import numpy as np

IndexKind = Literal["flat", "ivf", "hnsw"]

EXACT_MAX_FLOATS = 1 << 24  # n * d; 16M floats = 64 MB scanned per query (~5 ms, 1 core)
APPROX_KIND: IndexKind = "hnsw"
IVF_TRAIN_PER_LIST = 64  # training sample = nlist * this (faiss warns below 39)
IVF_PROBE_FRACTION = 1 / 32  # lists probed; bench/gallery.py: recall@10 >= 0.95
HNSW_M, HNSW_EF_CONSTRUCTION, HNSW_EF_SEARCH = 32, 40, 256  # bench: recall@10 0.97 at 100k
HNSW_PCA_DIM = 128  # graph built in this many PCA dimensions (0: full vectors)
REFINE_K_FACTOR = 8  # exact re-ranking of k * this graph candidates
PCA_TRAIN_MAX = 100_000


@dataclass(frozen=True)
class IndexParams:
    kind: IndexKind
    nlist: int = 0  # IVF
    nprobe: int = 0
    m: int = HNSW_M  # HNSW
    ef_construction: int = HNSW_EF_CONSTRUCTION
    ef_search: int = HNSW_EF_SEARCH
    pca_dim: int = HNSW_PCA_DIM
    k_factor: int = REFINE_K_FACTOR

    def to_json(self) -> dict[str, object]:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> IndexParams:
        return cls(**{k: v for k, v in d.items() if k in {f.name for f in fields(cls)}})


def choose_params(n: int, d: int, kind: IndexKind | None = None) -> IndexParams:
    """Index kind and parameters for ``n`` vectors of dimension ``d`` (``kind`` forces one)."""
    kind = kind or ("flat" if n * d <= EXACT_MAX_FLOATS else APPROX_KIND)
    if kind == "ivf":
        # ~sqrt(n) lists, a power of two: k-means training on 2 cores stays about a minute at
        # 1M x 768 (4 sqrt(n) lists would cost 16x that for little latency gain).
        nlist = 2 ** max(4, round(math.log2(math.sqrt(max(n, 1)))))
        return IndexParams("ivf", nlist, max(1, round(nlist * IVF_PROBE_FRACTION)))
    if kind == "hnsw":  # module settings read at call time (tests and benches vary them)
        return IndexParams(
            "hnsw",
            m=HNSW_M,
            ef_construction=HNSW_EF_CONSTRUCTION,
            ef_search=HNSW_EF_SEARCH,
            pca_dim=HNSW_PCA_DIM,
            k_factor=REFINE_K_FACTOR,
        )
    return IndexParams(kind)


def build_index(vectors: np.ndarray, ids: np.ndarray, params: IndexParams) -> faiss.Index:
    """A new index holding ``vectors`` [N, D] (float32, unit norm) under ``ids`` [N] (int64)."""
    vectors = np.ascontiguousarray(vectors, dtype=np.float32)
    ids = np.ascontiguousarray(ids, dtype=np.int64)
    d = vectors.shape[1]
    if params.kind == "flat":
        index: faiss.Index = faiss.IndexIDMap2(faiss.IndexFlatIP(d))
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
            n_train = min(len(vectors), PCA_TRAIN_MAX)
            sample = np.random.default_rng(0).choice(len(vectors), n_train, replace=False)
            refine.train(vectors[np.sort(sample)])
            index = faiss.IndexIDMap2(refine)
        else:
            index = faiss.IndexIDMap2(hnsw)
    else:
        quantizer = faiss.IndexFlatIP(d)
        ivf = faiss.IndexIVFFlat(quantizer, d, params.nlist, faiss.METRIC_INNER_PRODUCT)
        n_train = min(len(vectors), params.nlist * IVF_TRAIN_PER_LIST)
        if n_train < params.nlist:
            raise ValueError(f"IVF with {params.nlist} lists needs >= {params.nlist} vectors")
        # Deterministic training sample, so a rebuild gives the same index.
        sample = np.random.default_rng(0).choice(len(vectors), n_train, replace=False)
        ivf.train(vectors[np.sort(sample)])
        ivf.nprobe = params.nprobe
        index = ivf
    if len(vectors):
        index.add_with_ids(vectors, ids)
    return index


def set_search_params(index: faiss.Index, params: IndexParams) -> None:
    """Search-time knobs are not all serialised by faiss; set them after reading an index."""
    if params.kind == "ivf":
        faiss.extract_index_ivf(index).nprobe = params.nprobe
    elif params.kind == "hnsw":
        hnsw_of(index).hnsw.efSearch = params.ef_search
        inner = faiss.downcast_index(faiss.downcast_index(index).index)
        if isinstance(inner, faiss.IndexRefine):
            inner.k_factor = params.k_factor


def hnsw_of(index: faiss.Index) -> faiss.IndexHNSW:
    """The HNSW graph inside an index made by :func:`build_index` (``kind="hnsw"``)."""
    inner = faiss.downcast_index(faiss.downcast_index(index).index)
    if isinstance(inner, faiss.IndexRefine):
        inner = faiss.downcast_index(faiss.downcast_index(inner.base_index).index)
    return inner
