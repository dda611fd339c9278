"""Gallery benchmarks: indexing throughput per extractor, search latency and recall per size.

    python bench/gallery.py throughput            # tiles/s of each extractor on CPU
    python bench/gallery.py search --sizes 10000 100000 1000000 --dim 768

Search data: unit vectors with a low intrinsic dimension (a random 64-d Gaussian mapped to D
dimensions plus isotropic noise), queries are noisy copies of gallery vectors: the structure
real descriptors have. (Uniformly random vectors in 768-d have no meaningful neighbours, so
no approximate index can return "their" top-10.) Recall@10 of each approximate setting is
measured against exact search on the same queries in the same run.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import faiss
import numpy as np

from worker.gallery.index import (
    HNSW_EF_CONSTRUCTION,
    HNSW_M,
    HNSW_PCA_DIM,
    IndexParams,
    build_index,
    choose_params,
    hnsw_of,
)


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


def latency_ms(index: faiss.Index, q: np.ndarray, k: int = 10, n: int = 50) -> float:
    """Median single-query latency (one query per call, as the pipeline searches), on one
    thread: on shared cores OpenMP spinning makes single queries slower with more threads."""
    threads = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)
    ts = []
    for i in range(min(n, len(q))):
        t = time.perf_counter()
        index.search(q[i : i + 1], k)
        ts.append(time.perf_counter() - t)
    faiss.omp_set_num_threads(threads)
    return 1000 * float(np.median(ts))


def recall_at(found: np.ndarray, truth: np.ndarray) -> float:
    return float(
        np.mean([len(set(f) & set(t)) / len(t) for f, t in zip(found, truth, strict=True)])
    )


def _bench_ivf(
    x: np.ndarray, ids: np.ndarray, q: np.ndarray, truth: np.ndarray, n: int, auto: IndexParams
) -> None:
    t = time.perf_counter()
    ivf = build_index(x, ids, auto)
    tb = time.perf_counter() - t
    ivf_inner = faiss.extract_index_ivf(ivf)
    for nprobe in sorted(
        {max(1, auto.nprobe // 4), auto.nprobe // 2, auto.nprobe, 2 * auto.nprobe}
    ):
        ivf_inner.nprobe = nprobe
        _, found = ivf.search(q, 10)
        tag = f"ivf{auto.nlist} nprobe={nprobe}" + (" *" if nprobe == auto.nprobe else "")
        print(
            f"{n:8d} {tag:24s} {tb:8.1f} {latency_ms(ivf, q):9.2f} {recall_at(found, truth):9.3f}",
            flush=True,
        )
    del ivf


def bench_search(
    sizes: list[int],
    d: int,
    n_queries: int,
    hnsw_max: int,
    hnsw_m: int,
    hnsw_efc: int,
    skip_ivf: bool,
    pca_dim: int,
) -> None:
    print(f"D={d}, {n_queries} queries, k=10, faiss threads={faiss.omp_get_max_threads()}")
    print(f"{'N':>8s} {'index':24s} {'build s':>8s} {'ms/query':>9s} {'recall@10':>9s}")
    for n in sizes:
        x, q = synthetic(n, d, n_queries)
        ids = np.arange(n, dtype=np.int64)
        t = time.perf_counter()
        flat = build_index(x, ids, IndexParams("flat"))
        tb = time.perf_counter() - t
        _, truth = flat.search(q, 10)
        print(
            f"{n:8d} {'flat (exact)':24s} {tb:8.1f} {latency_ms(flat, q):9.2f} {1.0:9.3f}",
            flush=True,
        )
        del flat
        if not skip_ivf:
            _bench_ivf(x, ids, q, truth, n, choose_params(n, d, "ivf"))

        if n <= hnsw_max:
            hp = IndexParams("hnsw", m=hnsw_m, ef_construction=hnsw_efc, pca_dim=pca_dim)
            t = time.perf_counter()
            hnsw = build_index(x, ids, hp)
            tb = time.perf_counter() - t
            default = choose_params(n, d)
            for ef in (64, 128, 256):
                hnsw_of(hnsw).hnsw.efSearch = ef
                _, found = hnsw.search(q, 10)
                pca = f"PCA{pca_dim}," if 0 < pca_dim < d else ""
                star = (
                    " *"
                    if (ef, hp.m, hp.pca_dim, hp.ef_construction)
                    == (default.ef_search, default.m, default.pca_dim, default.ef_construction)
                    else ""
                )
                tag = f"{pca}HNSW{hnsw_m} efC={hnsw_efc} ef={ef}{star}"
                print(
                    f"{n:8d} {tag:24s} {tb:8.1f} {latency_ms(hnsw, q):9.2f} "
                    f"{recall_at(found, truth):9.3f}",
                    flush=True,
                )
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
    s.add_argument("--skip-ivf", action="store_true")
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
        )
    else:
        bench_throughput(args.tiles, args.size)


if __name__ == "__main__":
    main()
