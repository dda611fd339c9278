"""The trainer's numba kernels alone, under each of numba's threading layers (one process per
layer: numba picks its layer once per process).

    python bench/train_kernels.py --layers workqueue tbb omp

Times SSIM inputs, the separable blur, Adam, and SH colours forward / backward at a training
step's sizes (a 256 x 192 RGB view, 26k Gaussians with degree-3 SH), 2 threads and 1, medians
of ``--reps`` calls. bench/README.md, "numba's threading layer", has the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def measure(reps: int) -> dict[str, dict[str, float]]:
    import numba
    import numpy as np

    from worker.splat._jit import threading_layer, train_kernels

    threading_layer()
    tk = train_kernels()
    rng = np.random.default_rng(0)
    h, w, c, n = 192, 256, 3, 26_000
    img, tgt = rng.random((h, w, c), dtype=np.float32), rng.random((h, w, c), dtype=np.float32)
    maps, blurred = np.empty((3 * c, h, w), np.float32), np.empty((3 * c, h, w), np.float32)
    g = np.exp(-0.5 * ((np.arange(11) - 5) / 1.5) ** 2).astype(np.float32)
    g /= g.sum()
    p, grad = rng.random(n * 45, dtype=np.float32), rng.random(n * 45, dtype=np.float32)
    m, v = np.zeros_like(p), np.zeros_like(p)
    sh_dc = rng.random((n, 1, 3), dtype=np.float32)
    sh_rest = rng.random((n, 15, 3), dtype=np.float32)
    means = rng.random((n, 3), dtype=np.float32)
    campos, fwd = np.zeros(3, np.float32), np.array([0, 0, 1], np.float32)
    col, g_dc, g_rest = np.empty((n, 3), np.float32), np.empty_like(sh_dc), np.empty_like(sh_rest)
    f32 = np.float32
    calls: dict[str, Callable[[], object]] = {
        "SSIM inputs": lambda: tk.ssim_inputs(img, tgt, maps),
        "separable blur (9 channels)": lambda: tk.blur_separable(maps, g, blurred),
        "Adam (1.17M values)": lambda: tk.adam_step(p, grad, m, v, f32(0.9), f32(0.999),
                                                    f32(1e-3), f32(1.0), f32(1e-15)),
        "SH colours, forward": lambda: tk.sh_colors_fwd(sh_dc, sh_rest, means, campos, fwd,
                                                        False, 3, col),
        "SH colours, backward": lambda: tk.sh_colors_bwd(col, col, means, campos, fwd, False, 3,
                                                         g_dc, g_rest),
    }
    out: dict[str, dict[str, float]] = {}
    for threads in (2, 1):
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        for name, call in calls.items():
            call()  # compiled / cached before timing
            times = []
            for _ in range(reps):
                t0 = time.perf_counter()
                call()
                times.append(time.perf_counter() - t0)
            out.setdefault(name, {})[f"{threads}T"] = 1e3 * statistics.median(times)
    out["_layer"] = {numba.threading_layer(): 0.0}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--layers", nargs="+", default=["workqueue", "tbb"],
                    choices=("workqueue", "tbb", "omp", "auto"),
                    help="numba threading layers (auto: worker.splat._jit's choice)")
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(measure(args.reps)))
        return
    results = {}
    for layer in args.layers:
        env = {k: v for k, v in os.environ.items() if k != "NUMBA_THREADING_LAYER"}
        if layer != "auto":
            env["NUMBA_THREADING_LAYER"] = layer
        run = subprocess.run([sys.executable, __file__, "--child", "--reps", str(args.reps)],
                             cwd=ROOT, env=env, capture_output=True, text=True)
        if run.returncode:
            sys.exit(f"layer {layer}: {run.stderr.strip().splitlines()[-1]}")
        res = json.loads(run.stdout.strip().splitlines()[-1])
        ran = next(iter(res.pop("_layer")))
        results[f"{layer} ({ran})" if layer == "auto" else layer] = res
    cols = [f"{layer} {t}" for layer in results for t in ("2T", "1T")]
    print(f"cpus: {os.cpu_count()}, load average {os.getloadavg()[0]:.1f}; "
          f"medians of {args.reps}, ms")
    print("| kernel | " + " | ".join(cols) + " |")
    print("|---|" + "---:|" * len(cols))
    for name in next(iter(results.values())):
        cells = [f"{results[layer][name][t]:.2f}" for layer in results for t in ("2T", "1T")]
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
