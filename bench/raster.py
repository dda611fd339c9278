"""Benchmark: rasterize forward+backward, the CPU backend vs the naive pure-PyTorch reference.

The CPU backend runs numba's kernels or the compiled ones (tile binning with the reach test
and compositing in ``_composite.cpp``, AVX2 or AVX-512; projection and its backward in
``_project.cpp``); the main
table times them rep by rep in turn, with the reference in the same run: ``compiled`` is what a
query uses where the extensions were built (AVX-512 where the CPU has it), ``avx2`` and
``avx512`` force one instruction set, ``numba`` is the fallback.

Scene ("box", the main table): N random anisotropic Gaussians in a 2.4 x 2.4 x 2 box 3..5 units
in front of the camera (scales 0.01..0.05, opacities 0.1..1, random rotations and colours).
Pinhole: 53 deg FOV; ortho: the box's 2.4 units span the image. Both backends get the same
float32 inputs; the loss is a random weighting of image and alpha. Times are medians (wall
clock) after a warm-up call that compiles the kernels; the reference is timed on fewer runs.

``--layouts`` adds adversarial scenes at one size and count, each timed against the reference
in the same run: uniform (random over the whole view, scales spread 0.005..0.2), large (the
box plus 16 Gaussians each covering most of the image), tiny (sub-pixel Gaussians), stacked
(all on the optical axis, behind one another, translucent: every pixel of the centre sees all).
``--stages`` times each stage of the compiled backend (projection, binning + depth sort,
forward compositing, backward compositing, per-Gaussian reduction, projection backward, and the
torch glue around them). Where the time goes is written down in bench/README.md.

    python bench/raster.py [--reps 15] [--ref-reps 2] [--sizes 128 256] [--threads 1 2]
    python bench/raster.py --layouts --stages --sizes 256 --counts 20000 --threads 2
    python bench/raster.py --skip-table --lanes --sizes 256
    python bench/raster.py --sizes 256 --counts 20000 --threads 2 --compositing numba avx2 avx512
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import torch

from worker.splat import rasterize


def scene(n: int, seed: int = 0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    means = torch.rand(n, 3, generator=g) * torch.tensor([2.4, 2.4, 2.0]) + torch.tensor(
        [-1.2, -1.2, 3.0]
    )
    quats = torch.randn(n, 4, generator=g)
    scales = torch.exp(torch.rand(n, 3, generator=g) * math.log(5.0)) * 0.01
    opacities = torch.rand(n, generator=g) * 0.9 + 0.1
    colors = torch.rand(n, 3, generator=g)
    return [means, quats, scales, opacities, colors]


def layout(name: str, n: int, model: str = "pinhole", seed: int = 0) -> list[torch.Tensor]:
    """The adversarial scenes of ``--layouts`` (see the module docstring), N Gaussians each."""
    g = torch.Generator().manual_seed(seed)
    means, quats, scales, opacities, colors = scene(n, seed)
    if name == "box":
        pass
    elif name == "uniform":
        # Anywhere in the view (pinhole: x, y within the frustum at depths 2..10).
        # Over the whole image for either camera: inside the pinhole frustum (x/z within
        # +-0.5), or the ortho view's 2.4 units, at depths 2..10.
        z = torch.rand(n, generator=g) * 8.0 + 2.0
        u = torch.rand(n, 2, generator=g) - 0.5
        xy = u * z[:, None] if model == "pinhole" else u * 2.4
        means = torch.cat([xy, z[:, None]], 1)
        scales = torch.exp(torch.rand(n, 3, generator=g) * math.log(40.0)) * 0.005
    elif name == "large":
        k = 16
        means[:k] = torch.rand(k, 3, generator=g) * torch.tensor([0.4, 0.4, 1.0]) + torch.tensor(
            [-0.2, -0.2, 3.0])
        scales[:k] = torch.rand(k, 3, generator=g) * 1.0 + 1.0
        opacities[:k] = 0.05
    elif name == "tiny":
        scales = torch.exp(torch.rand(n, 3, generator=g) * math.log(3.0)) * 0.001
    elif name == "stacked":
        means = torch.zeros(n, 3)
        means[:, 2] = torch.linspace(3.0, 8.0, n)
        means[:, :2] = (torch.rand(n, 2, generator=g) - 0.5) * 0.02
        scales = torch.full((n, 3), 0.3)
        opacities = torch.full((n,), 0.002)
    else:
        raise ValueError(f"unknown layout {name!r}")
    return [means, quats, scales, opacities, colors]


LAYOUTS = ("box", "uniform", "large", "tiny", "stacked")
# Stacked runs a tenth of --layout-count: every pixel of the centre sees every Gaussian, and
# the reference needed ~100 s at 2k Gaussians (ortho) already.
COUNT_DIVISOR = {"stacked": 10}


def camera(size: int, model: str) -> torch.Tensor:
    f = float(size) if model == "pinhole" else size / 2.4
    return torch.tensor([[f, 0.0, size / 2], [0.0, f, size / 2], [0.0, 0.0, 1.0]])


def time_fwd_bwd(params: list[torch.Tensor], K: torch.Tensor, size: int, model: str,
                 backend: str, reps: int,
                 compositing: str = "auto") -> tuple[float, int]:  # fmt: skip
    from worker.splat import _cpu

    _cpu.COMPOSITING = compositing  # type: ignore[assignment]
    leaves = [p.clone().requires_grad_(True) for p in params]
    w = torch.rand(size, size, 3, generator=torch.Generator().manual_seed(1))
    times = []
    n_isect = 0
    for _ in range(reps):
        for p in leaves:
            p.grad = None
        t0 = time.perf_counter()
        img, alpha, info = rasterize(*leaves, torch.eye(4), K, size, size, camera_model=model,
                                     backend=backend)  # fmt: skip
        ((img * w).sum() + alpha.sum()).backward()
        times.append(time.perf_counter() - t0)
        n_isect = info["n_isect"]
    return statistics.median(times), n_isect


def _reduce(kn: object, simd: object, ids: object, g_isect: object, n: int) -> tuple:
    """The per-Gaussian gradients of means2d and conics as the backend returns them (the
    compiled reduction writes the four arrays; numba's one [N, 9] array, split by copies)."""
    import numpy as np

    if simd is None:
        g_all = np.zeros((n, 9), np.float32)
        kn.reduce_isect(ids, g_isect, g_all)
        return np.ascontiguousarray(g_all[:, 0:2]), np.ascontiguousarray(g_all[:, 2:5])
    g_m2, g_cn = np.empty((n, 2), np.float32), np.empty((n, 3), np.float32)
    simd.reduce_pairs(ids, g_isect, [g_m2, g_cn, np.empty(n, np.float32),
                                     np.empty((n, 3), np.float32)])  # fmt: skip
    return g_m2, g_cn


def time_stages(params: list[torch.Tensor], K: torch.Tensor, size: int, model: str,
                reps: int, compositing: str = "numba") -> dict[str, float]:
    """Median ms of each stage of the CPU backend, called as rasterize_cpu calls them."""
    import numba
    import numpy as np

    from worker.splat import _cpu

    kn, threads = _cpu._kernels(), numba.get_num_threads()
    simd, pj = (None, None) if compositing == "numba" else (_cpu.compiled_compositing(),
                                                            _cpu.compiled_projection())
    isa = compositing if compositing in ("avx2", "avx512") else "best"
    m, q, sc, op, col = (_cpu._np(p.detach().contiguous()) for p in params)
    n, ortho = m.shape[0], model == "ortho"
    fx, fy, cx, cy = _cpu._intrinsics(K)
    vm = np.eye(4, dtype=np.float32)
    tiles = (size + _cpu.TILE - 1) // _cpu.TILE
    w = np.random.default_rng(1).random((size, size, 3), dtype=np.float32)
    out: dict[str, list[float]] = {}

    def tick(name: str, t0: float) -> float:
        t1 = time.perf_counter()
        out.setdefault(name, []).append(1e3 * (t1 - t0))
        return t1

    for _ in range(reps):
        m2, cn = np.zeros((n, 2), np.float32), np.zeros((n, 3), np.float32)
        dep, rad, rects = np.zeros(n, np.float32), np.zeros(n, np.int32), np.zeros((n, 4), np.int32)
        t = time.perf_counter()
        if pj is None:
            kn.project_fwd(m, q, sc, vm, fx, fy, cx, cy, size, size, 0.01, ortho, m2, cn, dep,
                           rad, rects)  # fmt: skip
            t = tick("project", t)
            offsets, ids = kn.bin_tiles(rects, dep, rad, tiles * tiles, tiles)
        else:
            pj.project_fwd(m, q, sc, vm, fx, fy, cx, cy, size, size, 0.01, ortho, m2, cn, dep,
                           rad, rects, threads)  # fmt: skip
            t = tick("project", t)
            offsets = np.empty(tiles * tiles + 1, np.int64)
            ids, masks, prep, _ = simd.bin_pairs(m2, cn, op, rects, dep, rad, size, size,
                                                 offsets, threads)  # fmt: skip
            ids, masks = np.frombuffer(ids, np.int32), np.frombuffer(masks, np.uint32)
        t = tick("bin+sort", t)
        color, final_t = np.zeros((size, size, 3), np.float32), np.ones((size, size), np.float32)
        last, ones = np.zeros((size, size), np.int32), np.ones((size, size), np.float32)
        row_used = np.zeros(ids.shape[0], np.uint16 if simd is None else np.uint32)
        g_isect = np.empty((ids.shape[0], 9), np.float32)
        t = time.perf_counter()
        if simd is None:
            kn.raster_fwd(m2, cn, op, col, offsets, ids, size, size, color, final_t, last,
                          row_used)  # fmt: skip
            t = tick("forward", t)
            kn.raster_bwd(m2, cn, op, col, offsets, ids, size, size, final_t, last, row_used, w,
                          ones, g_isect)  # fmt: skip
        else:
            simd.raster_fwd(prep, col, offsets, ids, masks, size, size, 3, color, final_t, last,
                            row_used, threads, isa)  # fmt: skip
            t = tick("forward", t)
            simd.raster_bwd(prep, col, offsets, ids, size, size, 3, final_t, last, row_used, w,
                            ones, g_isect, threads, isa)  # fmt: skip
        t = tick("backward", t)
        g_m2, g_cn = _reduce(kn, simd, ids, g_isect, n)
        t = tick("reduce", t)
        gm, gq, gs = np.zeros((n, 3), np.float32), np.zeros((n, 4), np.float32), np.zeros(
            (n, 3), np.float32)
        bwd_args = (m, q, sc, vm, fx, fy, cx, cy, size, size, ortho, rad, g_m2, g_cn, gm, gq,
                    gs)  # fmt: skip
        if pj is None:
            kn.project_bwd(*bwd_args)
        else:
            pj.project_bwd(*bwd_args, threads)
        tick("project bwd", t)
    med = {k: statistics.median(v) for k, v in out.items()}
    total, _ = time_fwd_bwd(params, K, size, model, "cpu", reps, compositing)
    med["glue"] = max(0.0, 1e3 * total - sum(med.values()))
    med["total"] = 1e3 * total
    med["pairs"] = float(ids.shape[0])
    return med


def lane_use(params: list[torch.Tensor], K: torch.Tensor, size: int,
             model: str) -> dict[str, float]:
    """How much of the compositing loops' work composites anything (numpy, outside the kernels).

    The forward kernel runs, per tile pair, every row of the Gaussian's footprint that its
    ellipse reaches, 16 lanes a row; a lane is useful where alpha >= 1/255. Counts the pairs,
    the pairs with a useful lane, the rows run and the useful lanes, from the compiled
    backend's own projection and tile rectangles (``rasterize``'s ``info``).
    """
    import numpy as np

    from worker.splat import _cpu

    with torch.no_grad():
        _, _, info = rasterize(*params, torch.eye(4), K, size, size, camera_model=model,
                               backend="cpu")  # fmt: skip
    m2, cn = info["means2d"].numpy(), info["conics"].numpy()
    rad, rects, op = info["radii"].numpy(), info["tile_rects"].numpy(), params[3].numpy()
    tile = _cpu.TILE
    pairs = useful_pairs = rows = lanes = 0
    for i in np.nonzero(rad > 0)[0]:
        a, b, c = (float(v) for v in cn[i])
        smax = math.log(max(float(op[i]), 1e-12) * 255.0)
        for ty in range(rects[i, 1], rects[i, 3]):
            ys = np.arange(ty * tile, (ty + 1) * tile) + 0.5
            for tx in range(rects[i, 0], rects[i, 2]):
                pairs += 1
                xs = np.arange(tx * tile, (tx + 1) * tile) + 0.5
                dx, dy = m2[i, 0] - xs[None, :], m2[i, 1] - ys[:, None]
                hit = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy <= smax
                if hit.any():
                    useful_pairs += 1
                    rows += int(hit.any(1).sum())
                    lanes += int(hit.sum())
    assert pairs == info["n_isect"]
    return {"pairs": pairs, "useful pairs": useful_pairs, "rows": rows, "useful lanes": lanes,
            "lane use": lanes / max(1, tile * rows)}


def _extras(args: argparse.Namespace, size: int, n: int) -> None:
    """The --layouts, --stages and --lanes tables."""
    if args.layouts:
        print(f"\nadversarial layouts, {size}x{size}, {n} Gaussians, {args.compositing[-1]} "
              f"compositing, threads {args.threads[-1]} (load {os.getloadavg()[0]:.1f})")
        print("| layout | camera | Gaussians | tile pairs | cpu (ms) | torch ref (ms) "
              "| ref / cpu |")
        print("|---|---|---:|---:|---:|---:|---:|")
        for name in LAYOUTS:
            nl = n // COUNT_DIVISOR.get(name, 1)
            for model in ("pinhole", "ortho"):
                params, K = layout(name, nl, model), camera(size, model)
                dt, n_isect = time_fwd_bwd(params, K, size, model, "cpu", args.reps,
                                           args.compositing[-1])
                t_ref, _ = time_fwd_bwd(params, K, size, model, "torch", args.ref_reps)
                print(f"| {name} | {model} | {nl} | {n_isect} | {1e3 * dt:.1f} | "
                      f"{1e3 * t_ref:.0f} | {t_ref / dt:.0f}x |", flush=True)
    if args.stages:
        names = ("project", "bin+sort", "forward", "backward", "reduce", "project bwd", "glue")
        print(f"\nstages (median ms), {size}x{size}, {n} Gaussians, numba threads "
              f"{args.threads[-1]} (load {os.getloadavg()[0]:.1f})")
        print("| layout | camera | compositing | Gaussians | tile pairs | " + " | ".join(names)
              + " | total |")
        print("|---|---|---|---:|---:|" + "---:|" * (len(names) + 1))
        for name in LAYOUTS if args.layouts else ("box",):
            nl = n // COUNT_DIVISOR.get(name, 1)
            for model in ("pinhole", "ortho"):
                for comp in args.compositing:
                    st = time_stages(layout(name, nl, model), camera(size, model), size, model,
                                     args.reps, comp)
                    print(f"| {name} | {model} | {comp} | {nl} | {st['pairs']:.0f} | "
                          + " | ".join(f"{st[k]:.1f}" for k in names)
                          + f" | {st['total']:.1f} |", flush=True)
    if args.lanes:
        print(f"\nlane use, box scene, {size}x{size}, {n} Gaussians (rows with a useful lane; "
              "16 lanes run per row)")
        for model in ("pinhole", "ortho"):
            u = lane_use(layout("box", n, model), camera(size, model), size, model)
            print(f"  {model}: " + ", ".join(f"{k} {v:.2f}" if isinstance(v, float) else
                                              f"{k} {v}" for k, v in u.items()))


def _check_compositing(kinds: list[str]) -> None:
    """Exit with a reason where a compiled kind asked for cannot run here."""
    from worker.splat import _cpu

    compiled = [c for c in kinds if c != "numba"]
    if compiled and _cpu.compiled_compositing() is None:
        raise SystemExit(f"compiled compositing unavailable: {_cpu.compiled_unavailable()}")
    if compiled and _cpu.compiled_projection() is None:
        raise SystemExit("compiled projection unavailable: "
                         f"{_cpu.compiled_projection_unavailable()}")
    isas = _cpu.compiled_compositing().isas() if compiled else ()
    if missing := [c for c in compiled if c != "compiled" and c not in isas]:
        raise SystemExit(f"this CPU cannot run {', '.join(missing)} (it runs {', '.join(isas)})")
    if compiled:
        print(f"compiled compositing instruction sets on this CPU: {', '.join(isas)} "
              f"('compiled' runs {isas[-1]})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--ref-reps", type=int, default=2)
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--counts", type=int, nargs="+", default=[5000, 20000, 50000])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2],
                    help="thread counts (numba's, and the compiled kernels') to time with")
    ap.add_argument("--compositing", nargs="+", choices=("numba", "compiled", "avx2", "avx512"),
                    default=["numba", "compiled"],
                    help="compositing kernels to time, interleaved (the last one for --layouts; "
                         "ratios to the first)")
    ap.add_argument("--layouts", action="store_true",
                    help="also time the adversarial layouts at the first size and the "
                         "--layout-count, each as a ratio to the reference")
    ap.add_argument("--layout-count", type=int, default=20000)
    ap.add_argument("--stages", action="store_true",
                    help="time each stage of the compiled backend per layout and camera")
    ap.add_argument("--lanes", action="store_true",
                    help="count the compositing loops' useful lanes (box scene, both cameras)")
    ap.add_argument("--skip-table", action="store_true",
                    help="only --layouts / --stages / --lanes")
    ap.add_argument("--torch-threads", type=int, default=1,
                    help="torch's intra-op threads (above 1, libgomp's spinning workers share "
                         "the cores with the kernels' threads; bench/README.md)")
    args = ap.parse_args()
    import numba

    # Single-threaded torch by default, as the trainer runs it: with 2 threads on 2 cores each
    # torch op (the loss, autograd's) leaves libgomp's worker spinning for milliseconds (~5
    # on an AMD Zen 5), a core the kernels' threads then share: fwd + bwd ~2x slower.
    torch.set_num_threads(args.torch_threads)

    load0 = os.getloadavg()[0]
    warm = scene(500)  # compile (or load from cache) before timing
    _check_compositing(args.compositing)
    for comp in args.compositing:
        for model in ("pinhole", "ortho"):
            time_fwd_bwd(warm, camera(64, model), 64, model, "cpu", 1, comp)
    print(f"cpus: {os.cpu_count()}, torch threads: {torch.get_num_threads()}, "
          f"load average at start: {load0:.1f}")
    cols = [(c, t) for t in args.threads for c in args.compositing]
    head = "".join(f" {c} {t}T (ms) |" for c, t in cols)
    ratio = "".join(f" ref / {c} {t}T |" for c, t in cols)
    first, others = args.compositing[0], args.compositing[1:]
    pairs = [(c, t) for t in args.threads for c in others]
    gain = "".join(f" {first} / {c} {t}T |" for c, t in pairs)
    n_cols = len(cols) * 2 + 1 + len(pairs)
    print(f"| camera | size | Gaussians | tile pairs |{head} torch ref (ms) |{ratio}{gain}")
    print("|---|---:|---:|---:|" + "---:|" * n_cols)
    for model in ("pinhole", "ortho") if not args.skip_table else ():
        for size in args.sizes:
            K = camera(size, model)
            for n in args.counts:
                params = scene(n)
                # Rep by rep in turn: a slow spell of this shared machine hits every column.
                runs: dict[tuple[str, int], list[float]] = {k: [] for k in cols}
                for _ in range(args.reps):
                    for c, t in cols:
                        numba.set_num_threads(t)
                        one, n_isect = time_fwd_bwd(params, K, size, model, "cpu", 1, c)
                        runs[c, t].append(one)
                t_cpu = {k: statistics.median(v) for k, v in runs.items()}
                t_ref, _ = time_fwd_bwd(params, K, size, model, "torch", args.ref_reps)
                cells = "".join(f" {1e3 * t_cpu[k]:.1f} |" for k in cols)
                ratios = "".join(f" {t_ref / t_cpu[k]:.0f}x |" for k in cols)
                gains = "".join(f" {t_cpu[first, t] / t_cpu[c, t]:.2f}x |" for c, t in pairs)
                print(f"| {model} | {size} | {n} | {n_isect} |{cells} {1e3 * t_ref:.0f} |"
                      f"{ratios}{gains}", flush=True)  # fmt: skip
    size, n = args.sizes[-1], args.layout_count
    numba.set_num_threads(args.threads[-1])
    _extras(args, size, n)
    print(f"load average at end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
