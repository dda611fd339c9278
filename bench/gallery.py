"""Gallery benchmarks: indexing throughput per extractor, search latency and recall per size.

    python bench/gallery.py throughput            # tiles/s of each extractor on CPU
    python bench/gallery.py search --sizes 10000 100000 1000000 --dim 768

Search data (``--data lowrank``, the default): unit vectors with a low intrinsic dimension (a
random 64-d Gaussian mapped to D dimensions plus isotropic noise), queries are noisy copies of
gallery vectors: the structure real descriptors have. ``--data iid``: uniformly random unit
vectors (no structure; past the query's own tile its "top-10" is noise that no approximate
index can find, so it shows the floor, not a target). ``--data shared-mean``: the default data
sharing one mean direction (90% of the energy, magnitude +-30%), on which ranking candidates by
inner product fails (see worker/gallery/index.py). Recall@10 of each approximate setting is
measured against exact search on the same queries in the same run; ms/query is the median
single-query latency on one faiss thread, build s uses the default threads.

Rows: the automatically chosen setting (``choose_params``) is marked ``*``. ``...RFlat L2`` is
the ``pq`` kind it picks above the exact threshold (shown at every size, for comparison), with
its re-ranking depth ``kf`` varied (k * kf candidates re-ranked exactly); ``IP`` rows are the
same scan ranking candidates by inner product, and with an inverted file (``np``: lists
probed); ``ivf`` is IVF-Flat, ``HNSW`` the previous default (built up to ``--hnsw-max``).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import faiss
import numpy as np

from worker.gallery import index as index_mod
from worker.gallery.index import (
    HNSW_EF_CONSTRUCTION,
    HNSW_M,
    HNSW_PCA_DIM,
    IndexParams,
    build_index,
    choose_params,
    hnsw_of,
)

Search = Callable[[np.ndarray, int], tuple[np.ndarray, np.ndarray]]


def synthetic(n: int, d: int, n_queries: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    basis = rng.normal(size=(64, d)).astype(np.float32)
    x = np.empty((n, d), np.float32)
    for i in range(0, n, 100_000):  # chunks keep the temporaries small at 1M x 768
        m = min(100_000, n - i)
        z = rng.normal(size=(m, 64)).astype(np.float32) @ basis
        z += (
            0.5
            * np.sqrt(64 / d)
            * np.linalg.norm(basis, axis=1).mean()
            * rng.normal(size=(m, d)).astype(np.float32)
        )
        x[i : i + m] = z / np.linalg.norm(z, axis=1, keepdims=True)
    pick = rng.choice(n, n_queries, replace=False)
    q = x[pick] + 0.03 * rng.normal(size=(n_queries, d)).astype(np.float32)
    return x, (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)


def synthetic_iid(n: int, d: int, n_queries: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = np.empty((n, d), np.float32)
    for i in range(0, n, 100_000):
        z = rng.normal(size=(min(100_000, n - i), d)).astype(np.float32)
        x[i : i + len(z)] = z / np.linalg.norm(z, axis=1, keepdims=True)
    q = x[rng.choice(n, n_queries, replace=False)]
    q = q + 0.03 * rng.normal(size=q.shape).astype(np.float32)
    return x, (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)


def synthetic_shared_mean(
    n: int, d: int, n_queries: int, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """``synthetic`` plus a mean direction all vectors share (90% of their energy, the
    magnitude along it varying by +-30%), as descriptors of one kind of imagery have."""
    x, _ = synthetic(n, d, 1, seed)
    rng = np.random.default_rng(seed + 1)
    mean = rng.normal(size=d).astype(np.float32)
    mean /= np.linalg.norm(mean)
    for i in range(0, n, 100_000):
        z = x[i : i + 100_000]
        a = (1 + 0.3 * rng.normal(size=(len(z), 1))).astype(np.float32)
        z *= np.float32(np.sqrt(0.1))
        z += np.float32(np.sqrt(0.9)) * a * mean
        z /= np.linalg.norm(z, axis=1, keepdims=True)
    q = x[rng.choice(n, n_queries, replace=False)]
    q = q + 0.03 * rng.normal(size=q.shape).astype(np.float32)
    return x, (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)


DATA = {"lowrank": synthetic, "iid": synthetic_iid, "shared-mean": synthetic_shared_mean}


def latency_ms(search: Search | faiss.Index, q: np.ndarray, k: int = 10, n: int = 50) -> float:
    """Median single-query latency (one query per call, as the pipeline searches), on one
    thread: on shared cores OpenMP spinning makes single queries slower with more threads."""
    if isinstance(search, faiss.Index):
        search = search.search
    threads = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)
    ts = []
    for i in range(min(n, len(q))):
        t = time.perf_counter()
        search(q[i : i + 1], k)
        ts.append(time.perf_counter() - t)
    faiss.omp_set_num_threads(threads)
    return 1000 * float(np.median(ts))


def recall_at(found: np.ndarray, truth: np.ndarray) -> float:
    return float(
        np.mean([len(set(f) & set(t)) / len(t) for f, t in zip(found, truth, strict=True)])
    )


def _row(n: int, tag: str, build_s: float, search: Search, q: np.ndarray, truth: np.ndarray):
    _, found = search(q, 10)
    print(
        f"{n:8d} {tag:48s} {build_s:8.1f} {latency_ms(search, q):9.2f} "
        f"{recall_at(found, truth):9.3f}",
        flush=True,
    )


def _timed(build: Callable[[], faiss.Index]) -> tuple[faiss.Index, float]:
    t = time.perf_counter()
    index = build()
    return index, time.perf_counter() - t


def _bench_pq(x, ids, q, truth, n: int, auto: IndexParams) -> None:
    """The "pq" kind as choose_params sets it, searched as the gallery does, re-ranking depth
    varied."""
    pq = choose_params(n, x.shape[1], "pq")
    index, tb = _timed(lambda: build_index(x, ids, pq))
    for kf in sorted({20, 40, pq.k_factor, 150}):
        p = IndexParams.from_json({**pq.to_json(), "k_factor": kf})
        star = " *" if p == auto else ""
        tag = f"PCAR{p.pca_dim},PQ{p.pq_m}x4fs,RFlat L2 kf={kf}{star}"
        _row(n, tag, tb, lambda q_, k, p=p: index_mod.search(index, p, q_, k), q, truth)


def _bench_factory(x, q, truth, n: int, spec: str, nprobes: tuple[int, ...], kf: int) -> None:
    """An alternative built by faiss.index_factory (inner product at every stage)."""
    d = x.shape[1]

    def build() -> faiss.Index:
        index = faiss.index_factory(d, spec, faiss.METRIC_INNER_PRODUCT)
        ivf = faiss.try_extract_index_ivf(index)
        n_train = min(n, max(100_000, 64 * ivf.nlist) if ivf is not None else 100_000)
        sample = np.random.default_rng(0).choice(n, n_train, replace=False)
        index.train(x[np.sort(sample)])
        for i in range(0, n, index_mod.ADD_CHUNK):
            index.add(x[i : i + index_mod.ADD_CHUNK])
        return index

    index, tb = _timed(build)
    faiss.downcast_index(index).k_factor = kf
    ivf = faiss.try_extract_index_ivf(index)
    for nprobe in nprobes if ivf is not None else (0,):
        if ivf is not None:
            ivf.nprobe = nprobe
        tag = f"{spec} IP kf={kf}" + (f" np={nprobe}" if nprobe else "")
        _row(n, tag, tb, index.search, q, truth)


def _bench_ivf(x, ids, q, truth, n: int, auto: IndexParams) -> None:
    ivf, tb = _timed(lambda: build_index(x, ids, auto))
    ivf_inner = faiss.extract_index_ivf(ivf)
    for nprobe in sorted({auto.nprobe, 4 * auto.nprobe, 16 * auto.nprobe}):
        ivf_inner.nprobe = min(nprobe, auto.nlist)
        _row(n, f"ivf{auto.nlist} nprobe={ivf_inner.nprobe}", tb, ivf.search, q, truth)


def bench_search(
    sizes: list[int],
    d: int,
    n_queries: int,
    hnsw_max: int,
    hnsw_m: int,
    hnsw_efc: int,
    skip_ivf: bool,
    pca_dim: int,
    data: str = "lowrank",
    alternatives: bool = True,
) -> None:
    print(
        f"D={d}, data={data}, {n_queries} queries, k=10, "
        f"faiss threads={faiss.omp_get_max_threads()} (ms/query: 1 thread)"
    )
    print(f"{'N':>8s} {'index':48s} {'build s':>8s} {'ms/query':>9s} {'recall@10':>9s}")
    for n in sizes:
        x, q = DATA[data](n, d, n_queries)
        ids = np.arange(n, dtype=np.int64)
        auto = choose_params(n, d)
        flat, tb = _timed(lambda x=x, ids=ids: build_index(x, ids, IndexParams("flat")))
        _, truth = flat.search(q, 10)
        star = " *" if auto.kind == "flat" else ""
        _row(n, f"flat (exact){star}", tb, flat.search, q, truth)
        del flat
        _bench_pq(x, ids, q, truth, n, auto)
        if alternatives:
            # The same PCA + PQ scan ranking candidates by inner product (faiss' default):
            # as good on this data, but see worker/gallery/index.py on descriptors that share
            # a mean.
            _bench_factory(x, q, truth, n, "PCAR128,PQ64x4fs,RFlat", (), 100)
            # An inverted file in front of the scan: fewer codes scanned, neighbours missed.
            nlist = 1024 if n >= 100_000 else 256
            _bench_factory(
                x, q, truth, n, f"PCAR128,IVF{nlist},PQ64x4fs,RFlat", (nlist // 16, nlist // 4), 100
            )
        if not skip_ivf:
            _bench_ivf(x, ids, q, truth, n, choose_params(n, d, "ivf"))

        if n <= hnsw_max:
            hp = IndexParams("hnsw", m=hnsw_m, ef_construction=hnsw_efc, pca_dim=pca_dim)
            hnsw, tb = _timed(lambda x=x, ids=ids, hp=hp: build_index(x, ids, hp))
            for ef in (64, 128, 256):
                hnsw_of(hnsw).hnsw.efSearch = ef
                pca = f"PCA{pca_dim}," if 0 < pca_dim < d else ""
                tag = f"{pca}HNSW{hnsw_m},RFlat kf={hp.k_factor} efC={hnsw_efc} ef={ef}"
                _row(n, tag, tb, hnsw.search, q, truth)
            del hnsw
        del x


def bench_throughput(n_tiles: int, size: int) -> None:
    import torch

    from worker.features import get_extractor
    from worker.features.vit import VARIANTS, DinoVisionTransformer
    from worker.synth.render import SATELLITE_LIGHTING, render_topdown
    from worker.synth.town import make_town

    town = make_town(0)
    rng = np.random.default_rng(0)
    tiles = [
        render_topdown(
            town, tuple(rng.uniform(-300, 300, 2)), 240.0, size, 0.0, SATELLITE_LIGHTING, i
        )
        for i in range(n_tiles)
    ]
    print(f"{n_tiles} tiles of {size}x{size}, torch threads={torch.get_num_threads()}")
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / "dinov2_vits14_pretrain.pth"
        torch.manual_seed(0)
        torch.save(DinoVisionTransformer(VARIANTS["vits14"]).state_dict(), ckpt)  # random weights
        runs = [("offline", get_extractor("offline"))]
        for s in (224, 322):
            runs.append(
                (
                    f"dinov2_vits14 (random w.) {s}px",
                    get_extractor("dinov2_vits14", weights=ckpt, image_size=s),
                )
            )
        for name, ext in runs:
            t = time.perf_counter()
            if not ext.is_fitted:
                ext.fit(tiles)
            tf = time.perf_counter() - t
            t = time.perf_counter()
            v = ext.extract(tiles)
            te = time.perf_counter() - t
            fit = f", fit {tf:.1f} s" if tf > 0.01 else ""
            print(f"{name:34s} D={v.shape[1]:5d} {n_tiles / te:7.2f} tiles/s{fit}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    s = sub.add_parser("search")
    s.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    s.add_argument("--dim", type=int, default=768)
    s.add_argument("--queries", type=int, default=200)
    s.add_argument("--hnsw-max", type=int, default=100_000, help="skip HNSW builds above this")
    s.add_argument("--hnsw-m", type=int, default=HNSW_M)
    s.add_argument("--hnsw-efc", type=int, default=HNSW_EF_CONSTRUCTION)
    s.add_argument("--pca", type=int, default=HNSW_PCA_DIM, help="HNSW in PCA dims (0: none)")
    s.add_argument("--skip-ivf", action="store_true", help="skip IVF-Flat (kind 'ivf')")
    s.add_argument("--skip-alternatives", action="store_true", help="skip the faiss-factory rows")
    s.add_argument("--data", choices=sorted(DATA), default="lowrank")
    t = sub.add_parser("throughput")
    t.add_argument("--tiles", type=int, default=32)
    t.add_argument("--size", type=int, default=256)
    args = ap.parse_args()
    if args.what == "search":
        bench_search(
            args.sizes,
            args.dim,
            args.queries,
            args.hnsw_max,
            args.hnsw_m,
            args.hnsw_efc,
            args.skip_ivf,
            args.pca,
            args.data,
            not args.skip_alternatives,
        )
    else:
        bench_throughput(args.tiles, args.size)


if __name__ == "__main__":
    main()
