"""Benchmark: rasterize forward+backward, compiled CPU backend vs the naive pure-PyTorch reference.

Scene: N random anisotropic Gaussians in a 2.4 x 2.4 x 2 box 3..5 units in front of the camera
(scales 0.01..0.05, opacities 0.1..1, random rotations and colours), which fills the image.
Pinhole: 53 deg FOV; ortho: the box's 2.4 units span the image. Both backends get the same
float32 inputs; the loss is a random weighting of image and alpha. Times are medians (wall
clock) after a warm-up call that compiles the kernels; the reference is timed on fewer runs.

    python bench/raster.py [--reps 15] [--ref-reps 2] [--sizes 128 256] [--threads 1 2]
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


def camera(size: int, model: str) -> torch.Tensor:
    f = float(size) if model == "pinhole" else size / 2.4
    return torch.tensor([[f, 0.0, size / 2], [0.0, f, size / 2], [0.0, 0.0, 1.0]])


def time_fwd_bwd(params: list[torch.Tensor], K: torch.Tensor, size: int, model: str,
                 backend: str, reps: int) -> tuple[float, int]:  # fmt: skip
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--ref-reps", type=int, default=2)
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--counts", type=int, nargs="+", default=[5000, 20000, 50000])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2],
                    help="numba thread counts to time the compiled backend with")
    args = ap.parse_args()
    import numba

    # Single-threaded torch for both: the glue around the kernels and the reference's small
    # per-tile ops both ran faster with 1 thread than 2 on this (shared) 2-core machine.
    torch.set_num_threads(1)

    load0 = os.getloadavg()[0]
    warm = scene(500)
    for model in ("pinhole", "ortho"):  # compile (or load from cache) before timing
        time_fwd_bwd(warm, camera(64, model), 64, model, "cpu", 1)

    print(f"cpus: {os.cpu_count()}, torch threads: 1, load average at start: {load0:.1f}")
    head = "".join(f" cpu {t}T (ms) |" for t in args.threads)
    ratio = "".join(f" speed-up {t}T |" for t in args.threads)
    print(f"| camera | size | Gaussians | tile pairs |{head} torch ref (ms) |{ratio}")
    print("|---|---:|---:|---:|" + "---:|" * (2 * len(args.threads) + 1))
    for model in ("pinhole", "ortho"):
        for size in args.sizes:
            K = camera(size, model)
            for n in args.counts:
                params = scene(n)
                t_cpu = []
                for t in args.threads:
                    numba.set_num_threads(t)
                    dt, n_isect = time_fwd_bwd(params, K, size, model, "cpu", args.reps)
                    t_cpu.append(dt)
                t_ref, _ = time_fwd_bwd(params, K, size, model, "torch", args.ref_reps)
                cells = "".join(f" {1e3 * t:.1f} |" for t in t_cpu)
                ratios = "".join(f" {t_ref / t:.0f}x |" for t in t_cpu)
                print(f"| {model} | {size} | {n} | {n_isect} |{cells} {1e3 * t_ref:.0f} |{ratios}",
                      flush=True)  # fmt: skip
    print(f"load average at end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
