"""Benchmark: train 3DGS on a synthetic 30-view 256 px drone-style scene; time and held-out PSNR.

The scene is a dense ground-truth Gaussian set: a 3 x 3 textured ground (fields, a road grid,
noise) with six box "buildings" (textured roofs, shaded walls), about 55k Gaussians, rendered by
the compiled rasterizer from 30 oblique cameras on a ring (height 1.4, radius 2.2, 60 deg FOV);
6 held-out views sit between them at another height. Training starts, as after SfM, from 6000
points sampled on the true surfaces with 5 mm position noise and noisy colours.

    python bench/train.py [--iterations 2000] [--size 256] [--max-gaussians N]
    python bench/train.py --iterations 400 --compositing numba compiled   # both, same run
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np
import torch

from worker.splat import (
    GaussianModel,
    TrainConfig,
    TrainView,
    intrinsics,
    look_at,
    psnr,
    rasterize,
    train,
)
from worker.splat.trainer import resolve_max_gaussians


def _texture(x: np.ndarray, y: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Fields in a few greens/browns, a grey road grid, high-frequency noise."""
    fields = np.array([[0.25, 0.45, 0.15], [0.45, 0.55, 0.2], [0.55, 0.45, 0.3], [0.2, 0.35, 0.2]])
    cell = (np.floor(x * 2.0 + 7) * 3 + np.floor(y * 2.0 + 7) * 5).astype(int) % len(fields)
    col = fields[cell]
    stripes = 0.06 * np.sin(40.0 * (x + 0.3 * y))[:, None]
    col = col + stripes + 0.04 * rng.standard_normal((x.shape[0], 3))
    road = (np.abs(((x + 0.25) % 0.5) - 0.25) < 0.03) | (np.abs(((y + 0.25) % 0.5) - 0.25) < 0.03)
    col[road] = 0.55 + 0.03 * rng.standard_normal((int(road.sum()), 1))
    return np.clip(col, 0.0, 1.0)


def make_scene(seed: int = 0) -> dict[str, torch.Tensor]:
    rng = np.random.default_rng(seed)
    sp = 0.015
    g = np.arange(-1.5, 1.5, sp) + sp / 2
    gx, gy = np.meshgrid(g, g, indexing="ij")
    gx, gy = gx.ravel(), gy.ravel()
    means = [np.stack([gx, gy, np.zeros_like(gx)], 1)]
    colors = [_texture(gx, gy, rng)]
    scales = [np.tile([sp * 0.7, sp * 0.7, sp * 0.05], (gx.shape[0], 1))]
    normals = [np.tile([0.0, 0.0, 1.0], (gx.shape[0], 1))]
    boxes = [(-0.6, -0.5, 0.35, 0.3, 0.35), (0.5, -0.6, 0.3, 0.4, 0.2), (0.6, 0.5, 0.4, 0.3, 0.45),
             (-0.5, 0.6, 0.25, 0.25, 0.3), (0.0, 0.0, 0.3, 0.3, 0.15), (-1.0, 0.1, 0.2, 0.3, 0.25)]  # fmt: skip
    roofs = [(0.7, 0.3, 0.25), (0.5, 0.5, 0.55), (0.8, 0.75, 0.6), (0.3, 0.3, 0.35),
             (0.65, 0.2, 0.2), (0.9, 0.9, 0.85)]  # fmt: skip
    for (cx, cy, wx, wy, h), roof in zip(boxes, roofs, strict=False):
        for axis, sign in [(2, 1), (0, 1), (0, -1), (1, 1), (1, -1)]:
            # Face grid in its two in-plane axes.
            if axis == 2:
                u = np.arange(cx - wx / 2, cx + wx / 2, sp) + sp / 2
                v = np.arange(cy - wy / 2, cy + wy / 2, sp) + sp / 2
                uu, vv = (a.ravel() for a in np.meshgrid(u, v, indexing="ij"))
                pts = np.stack([uu, vv, np.full_like(uu, h)], 1)
                col = np.array(roof) + 0.05 * np.sin(60 * uu)[:, None]
            else:
                along = np.arange(-(wy if axis == 0 else wx) / 2, (wy if axis == 0 else wx) / 2, sp)
                up = np.arange(0, h, sp) + sp / 2
                aa, zz = (a.ravel() for a in np.meshgrid(along + sp / 2, up, indexing="ij"))
                if axis == 0:
                    pts = np.stack([np.full_like(aa, cx + sign * wx / 2), cy + aa, zz], 1)
                else:
                    pts = np.stack([cx + aa, np.full_like(aa, cy + sign * wy / 2), zz], 1)
                shade = 0.55 if axis == 0 else 0.75
                win = ((np.floor(zz / 0.05) + np.floor(aa / 0.05)) % 2 == 0) * 0.12
                col = np.array(roof)[None] * shade - win[:, None]
            col = np.clip(col + 0.03 * rng.standard_normal((pts.shape[0], 3)), 0, 1)
            nrm = np.zeros(3)
            nrm[axis] = sign
            means.append(pts)
            colors.append(col)
            normals.append(np.tile(nrm, (pts.shape[0], 1)))
            flat = np.full((pts.shape[0], 3), sp * 0.7)
            flat[:, axis] = sp * 0.05
            scales.append(flat)
    m = np.concatenate(means)
    n = m.shape[0]
    return {
        "means": torch.tensor(m, dtype=torch.float32),
        "colors": torch.tensor(np.concatenate(colors), dtype=torch.float32),
        "scales": torch.tensor(np.concatenate(scales), dtype=torch.float32),
        "normals": torch.tensor(np.concatenate(normals), dtype=torch.float32),
        "quats": torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1),
        "opacities": torch.full((n,), 0.98),
    }


def ring_views(
    scene: dict[str, torch.Tensor], n: int, size: int, height: float, phase: float
) -> list[TrainView]:
    fov = math.radians(60.0)
    f = 0.5 * size / math.tan(0.5 * fov)
    K = intrinsics(f, f, size / 2, size / 2)
    bg = torch.tensor([0.6, 0.7, 0.85])  # sky
    views = []
    for i in range(n):
        a = 2 * math.pi * (i + phase) / n
        eye = torch.tensor([2.2 * math.cos(a), 2.2 * math.sin(a), height])
        vm = look_at(eye, torch.tensor([0.0, 0.0, 0.1]))
        with torch.no_grad():
            img, _, _ = rasterize(
                scene["means"], scene["quats"], scene["scales"], scene["opacities"],
                scene["colors"], vm, K, size, size, background=bg,
            )  # fmt: skip
        views.append(TrainView(img.clamp(0, 1), vm, K, size, size))
    return views


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--iterations", type=int, default=2000)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--views", type=int, default=30)
    ap.add_argument("--sh-degree", type=int, default=3)
    ap.add_argument("--save", help="write the trained model to this .ply")
    ap.add_argument("--max-gaussians", type=int, default=None,
                    help="Gaussian budget (default: the trainer's per-pixel default)")  # fmt: skip
    ap.add_argument("--compositing", nargs="+",
                    choices=("auto", "numba", "compiled", "avx2", "avx512"),
                    default=["auto"],
                    help="the CPU backend's compositing kernels; several: one training each, "
                         "from the same start, in this order")  # fmt: skip
    args = ap.parse_args()
    from worker.splat import _cpu

    torch.manual_seed(0)
    load0 = os.getloadavg()[0]
    scene = make_scene()
    t0 = time.perf_counter()
    train_views = ring_views(scene, args.views, args.size, 1.4, 0.0)
    test_views = ring_views(scene, 6, args.size, 1.7, 0.5)
    t_gt = time.perf_counter() - t0

    rng = np.random.default_rng(1)
    idx = rng.choice(scene["means"].shape[0], 6000, replace=False)
    xyz = scene["means"][idx].numpy() + 0.005 * rng.standard_normal((6000, 3))
    rgb = np.clip(scene["colors"][idx].numpy() + 0.05 * rng.standard_normal((6000, 3)), 0, 1)
    init = GaussianModel.from_points(xyz, rgb, max_sh_degree=args.sh_degree)

    cfg = TrainConfig(iterations=args.iterations, sh_degree=args.sh_degree,
                      background=(0.6, 0.7, 0.85), max_gaussians=args.max_gaussians)  # fmt: skip
    every = max(1, args.iterations // 10)
    bg = torch.tensor([0.6, 0.7, 0.85])
    with torch.no_grad():
        init_scores = [psnr(init.render(v.viewmat, v.K, v.width, v.height, background=bg)[0],
                            torch.as_tensor(v.image)) for v in test_views]  # fmt: skip
    rows = []
    for comp in args.compositing:
        _cpu.COMPOSITING = comp
        log: list[tuple[int, float, int]] = []
        torch.manual_seed(0)
        t0 = time.perf_counter()
        c0 = time.process_time()
        model = train(
            train_views,
            init,
            cfg,
            progress=lambda i, loss, n, log=log: log.append((i, loss, n)) if i % every == 0
            else None,
        )
        t_train = time.perf_counter() - t0
        cpu_train = time.process_time() - c0
        if args.save:
            model.save_ply(args.save)
        with torch.no_grad():
            scores = [psnr(model.render(v.viewmat, v.K, v.width, v.height, background=bg)[0],
                           torch.as_tensor(v.image)) for v in test_views]  # fmt: skip
        print(f"compositing {comp}: {'iter':>6} {'loss':>8} {'gaussians':>10}")
        for i, loss, n in log:
            print(f"{i:>6} {loss:>8.4f} {n:>10}")
        rows.append((comp, t_train, cpu_train, model.num_gaussians, float(np.mean(scores))))

    print(f"scene: {scene['means'].shape[0]} ground-truth Gaussians, {args.views} train + 6 "
          f"held-out views at {args.size}x{args.size} (rendered in {t_gt:.1f} s)")  # fmt: skip
    # CPU time (all threads) is reported too: on a shared machine wall time includes waiting.
    print(f"load average: {load0:.1f} at start, {os.getloadavg()[0]:.1f} at end")
    budget = resolve_max_gaussians(cfg, train_views)
    print("| compositing | iterations | budget | wall (s) | ms/iter | CPU (s) | final Gaussians "
          "| held-out PSNR (dB) | init PSNR |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for comp, t_train, cpu_train, n_final, score in rows:
        print(f"| {comp} | {args.iterations} | {budget} | {t_train:.1f} | "
              f"{1e3 * t_train / args.iterations:.1f} | {cpu_train:.1f} | {n_final} | "
              f"{score:.2f} | {np.mean(init_scores):.2f} |")  # fmt: skip


if __name__ == "__main__":
    main()
