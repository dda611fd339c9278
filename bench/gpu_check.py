"""One prepared GPU check (issue 17): gsplat vs our CPU rasterizer, training, DINOv2, end to end.

Needs one NVIDIA GPU, a CUDA build of torch and gsplat (the project's optional ``[gpu]`` extra):

    pip install -e '.[gpu]'        # gsplat==1.5.3; its CUDA kernels are compiled on first use
    python bench/gpu_check.py [--json out.json] [--skip e2e]

Sections (about 3 minutes on one H100 once gsplat is compiled; the first gsplat import may spend
minutes compiling, reported on its own line):

1. ``raster``: the same random Gaussians and cameras (pinhole and ortho) through our CPU kernels
   and through gsplat on the GPU: image, alpha and the gradients of a fixed random loss w.r.t.
   means, quats, scales, opacities, colours and the 2D means, within the tolerances in ``TOL``.
2. ``train``: the 3DGS trainer, same options and views, on the CPU and on the GPU: steps/s, and
   the held-out PSNR of the GPU run no worse than the CPU run's by more than ``TOL``.
3. ``dinov2``: ViT-B/14 images/s on the GPU (and the CPU for comparison), descriptors of both
   devices with cosine >= ``TOL``. Fetched / cached weights are used when found, else random
   weights (said in the output: a throughput number, nothing about accuracy).
4. ``e2e``: one synthetic scene localized end to end with the ``paper`` preset and
   GEOLOC_DEVICE=cuda; prints stage timings, the true tile's rank, and where training ran.

Exit status: 0 all checks within tolerance; 1 a check out of tolerance or failed with an error;
2 not run: no CUDA device (the message says what is missing); 3 not run: gsplat not installed
(the message says how to install it).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

# `python bench/x.py` puts bench/ first on sys.path, where bench/service.py would shadow the
# `service` package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

GSPLAT_REQUIREMENT = "gsplat==1.5.3"  # = worker/splat/_gsplat.py and pyproject's [gpu] extra
SECTIONS = ("raster", "train", "dinov2", "e2e")
# Our CPU kernels follow gsplat's algorithm, but gsplat >= 1.4 sizes each Gaussian's screen
# footprint by its opacity (up to 3.33 sigma) where ours cuts at 3 sigma: fringe pixels of opaque
# Gaussians can differ by ~1e-2 in alpha. Everything else is float32 summation order.
TOL = {
    "image_mean_abs": 2e-3,
    "image_max_abs": 5e-2,
    "alpha_max_abs": 5e-2,
    "grad_rel_l2": 5e-2,  # ||g_gpu - g_cpu|| / ||g_cpu|| for each parameter
    "train_psnr_drop_db": 1.5,  # GPU-trained held-out PSNR >= CPU-trained - this
    "dinov2_min_cosine": 0.999,
}

Row = dict[str, Any]


def no_cuda_message() -> str | None:
    """Why this machine cannot run the check, or None when it can."""
    import torch

    if torch.cuda.is_available():
        return None
    build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "no CUDA (a CPU build)"
    return (
        "gpu_check: NOT RUN - no CUDA device is available "
        f"(torch {torch.__version__} built with {build}, "
        f"CUDA_VISIBLE_DEVICES={os.environ.get('CUDA_VISIBLE_DEVICES', '<unset>')}). "
        "Run it on a machine with an NVIDIA GPU and a CUDA build of torch, with the GPU extra "
        f"installed: pip install -e '.[gpu]' ({GSPLAT_REQUIREMENT})."
    )


# -- 1. rasterizer parity ----------------------------------------------------------------------
def _gaussians(n: int, seed: int) -> tuple[Any, ...]:
    import torch

    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * 0.6 + torch.tensor([0.0, 0.0, 4.0])
    quats = torch.randn(n, 4, generator=g)
    scales = torch.rand(n, 3, generator=g) * 0.08 + 0.02
    opacities = torch.rand(n, generator=g) * 0.9 + 0.05
    colors = torch.rand(n, 3, generator=g)
    return means, quats, scales, opacities, colors


def _render_with_grads(
    tensors: tuple[Any, ...], cam: dict[str, Any], backend: str, device: str, weights: Any
) -> dict[str, Any]:
    import torch

    from worker.splat import rasterize

    leaves = [t.to(device).clone().requires_grad_(True) for t in tensors]
    img, alpha, info = rasterize(*leaves, cam["viewmat"].to(device), cam["K"].to(device),
                                 cam["width"], cam["height"], camera_model=cam["model"],
                                 backend=backend)  # fmt: skip
    info["means2d"].retain_grad()
    w_img, w_alpha = (w.to(device) for w in weights)
    ((img * w_img).sum() + (alpha * w_alpha).sum()).backward()
    names = ("means", "quats", "scales", "opacities", "colors")
    grads = {k: t.grad.detach().cpu() for k, t in zip(names, leaves, strict=True)}
    grads["means2d"] = info["means2d"].grad.detach().reshape(-1, 2).cpu()
    if device != "cpu":
        torch.cuda.synchronize()
    return {"image": img.detach().cpu(), "alpha": alpha.detach().cpu(), "grads": grads,
            "visible": info["n_visible"]}  # fmt: skip


def raster_parity(
    ref: tuple[str, str] = ("cpu", "cpu"),
    test: tuple[str, str] = ("gsplat", "cuda"),
    n: int = 3000,
    size: tuple[int, int] = (192, 144),
) -> list[Row]:
    """(backend, device) ``test`` against ``ref`` on the same Gaussians and cameras."""
    import torch

    from worker.splat import intrinsics

    w, h = size
    vm = torch.eye(4)
    c, s = math.cos(0.15), math.sin(0.15)
    vm[:3, :3] = torch.tensor([[1.0, 0, 0], [0, c, -s], [0, s, c]])
    vm[:3, 3] = torch.tensor([0.1, -0.2, 0.3])
    cams = [
        {"model": "pinhole", "K": intrinsics(0.9 * w, 0.9 * w, w / 2, h / 2)},
        {"model": "ortho", "K": intrinsics(w / 4.0, w / 4.0, w / 2, h / 2)},
    ]
    tensors = _gaussians(n, seed=0)
    g = torch.Generator().manual_seed(1)
    weights = (torch.rand(h, w, 3, generator=g) - 0.5, torch.rand(h, w, 1, generator=g) - 0.5)
    rows = []
    for cam in cams:
        cam = {**cam, "viewmat": vm, "width": w, "height": h}
        a = _render_with_grads(tensors, cam, *ref, weights)
        b = _render_with_grads(tensors, cam, *test, weights)
        d_img = (a["image"] - b["image"]).abs()
        metrics = {
            "image_mean_abs": float(d_img.mean()),
            "image_max_abs": float(d_img.max()),
            "alpha_max_abs": float((a["alpha"] - b["alpha"]).abs().max()),
        }
        for k, ga in a["grads"].items():
            gb = b["grads"][k]
            metrics[f"grad_rel_l2[{k}]"] = float((gb - ga).norm() / ga.norm().clamp_min(1e-12))
        ok = all(
            v <= TOL["grad_rel_l2" if k.startswith("grad_rel_l2") else k]
            for k, v in metrics.items()
        )
        rows.append({
            "check": f"raster {cam['model']}: {test[0]}/{test[1]} vs {ref[0]}/{ref[1]}",
            "ok": ok, "gaussians": n, "size": f"{w}x{h}",
            "visible": (a["visible"], b["visible"]), **metrics,
        })  # fmt: skip
    return rows


# -- 2. training ---------------------------------------------------------------------------------
def _train_scene(views: int, size: int) -> tuple[list[Any], list[Any], Any]:
    """A textured ground plane and a block as ground-truth Gaussians; orbit views + top ortho."""
    import numpy as np
    import torch

    from worker.splat import GaussianModel, TrainView, intrinsics, look_at, rasterize

    side = 60
    gx, gy = torch.meshgrid(*(((torch.arange(side) + 0.5) / side * 2 - 1),) * 2, indexing="ij")
    means = torch.stack([gx.ravel(), gy.ravel(), torch.zeros(side * side)], 1)
    x, y = means[:, 0], means[:, 1]
    colors = torch.stack([0.5 + 0.4 * torch.sin(3 * x), 0.5 + 0.4 * torch.cos(4 * y),
                          0.5 + 0.3 * torch.sign(torch.sin(5 * x * y))], 1)  # fmt: skip
    block = means[(means[:, 0].abs() < 0.3) & (means[:, 1].abs() < 0.3)].clone()
    block[:, 2] = 0.3
    means = torch.cat([means, block])
    colors = torch.cat([colors, torch.tensor([[0.9, 0.2, 0.2]]).expand(len(block), 3)])
    k, sp = len(means), 2.0 / side
    gt = (means, torch.tensor([[1.0, 0, 0, 0]]).repeat(k, 1),
          torch.tensor([[sp * 0.7, sp * 0.7, sp * 0.1]]).repeat(k, 1), torch.full((k,), 0.95),
          colors.clamp(0, 1))  # fmt: skip
    K = intrinsics(0.8 * size, 0.8 * size, size / 2, size / 2)

    def orbit(n: int, phase: float) -> list[Any]:
        out = []
        for i in range(n):
            a = 2 * math.pi * (i + phase) / n
            eye = torch.tensor([2.0 * math.cos(a), 2.0 * math.sin(a), 2.0])
            vm = look_at(eye, torch.zeros(3))
            with torch.no_grad():
                img, _, _ = rasterize(*gt, vm, K, size, size, backend="cpu")
            out.append(TrainView(img, vm, K, size, size))
        return out

    train_views = orbit(views, 0.0)
    vm = look_at(torch.tensor([0.0, 0.0, 3.0]), torch.zeros(3), up=torch.tensor([0.0, 1.0, 0.0]))
    Ko = intrinsics(size / 2.4, size / 2.4, size / 2, size / 2)
    with torch.no_grad():
        img, _, _ = rasterize(*gt, vm, Ko, size, size, camera_model="ortho", backend="cpu")
    train_views.append(TrainView(img, vm, Ko, size, size, camera_model="ortho"))
    rng = np.random.default_rng(0)
    pts = means.numpy() + rng.normal(0, 0.03, means.shape).astype(np.float32)
    init = GaussianModel.from_points(pts[::4], np.full((len(pts[::4]), 3), 0.5, np.float32))
    return train_views, orbit(4, 0.5), init


def train_speed(
    devices: tuple[str, ...] = ("cpu", "cuda"),
    views: int = 24,
    size: int = 192,
    iterations: int = 500,
) -> list[Row]:
    """Steps/s and held-out PSNR of the same training run on each device."""
    import torch

    from worker.splat import TrainConfig, psnr, train

    train_views, test_views, init = _train_scene(views, size)
    out = []
    for dev in devices:
        cfg = TrainConfig(iterations=iterations, max_gaussians=30_000, device=dev)
        t = time.perf_counter()
        model = train(train_views, init, cfg)
        if dev != "cpu":
            torch.cuda.synchronize()
        secs = time.perf_counter() - t
        with torch.no_grad():
            p = [psnr(model.render(v.viewmat, v.K, v.width, v.height, backend="cpu")[0],
                      torch.as_tensor(v.image)) for v in test_views]  # fmt: skip
        out.append({"device": dev, "seconds": secs, "steps_per_s": iterations / secs,
                    "gaussians": model.num_gaussians,
                    "heldout_psnr_db": sum(p) / len(p)})  # fmt: skip
    rows = [{"check": f"train {r['device']}", "ok": True, "iterations": iterations,
             "views": f"{views + 1} x {size}px", **r} for r in out]  # fmt: skip
    if len(out) == 2:
        drop = out[0]["heldout_psnr_db"] - out[1]["heldout_psnr_db"]
        rows.append({
            "check": f"train {out[1]['device']} vs {out[0]['device']}",
            "ok": drop <= TOL["train_psnr_drop_db"], "psnr_drop_db": drop,
            "speedup": out[1]["steps_per_s"] / out[0]["steps_per_s"],
        })  # fmt: skip
    return rows


# -- 3. DINOv2 -------------------------------------------------------------------------------
def dinov2_throughput(
    arch: str = "vitb14",
    devices: tuple[str, ...] = ("cuda", "cpu"),
    images: int = 128,
    cpu_images: int = 16,
    batch: int = 32,
    image_size: int = 224,
    weights_dir: Path | None = None,
) -> list[Row]:
    import numpy as np
    import torch

    from worker.features import get_extractor
    from worker.features.dinov2_weights import find_weights
    from worker.features.vit import VARIANTS, DinoVisionTransformer

    env = os.environ.get("GEOLOC_WEIGHTS")
    path = Path(env) if env else find_weights(arch, False, weights_dir)[0]
    note = f"weights {path}"
    with tempfile.TemporaryDirectory(prefix="gpu-check-") as tmp:
        if path is None:
            torch.manual_seed(0)
            model = DinoVisionTransformer(VARIANTS[arch])
            with torch.no_grad():
                for prm in model.parameters():
                    prm.normal_(0, 0.02)
            path = Path(tmp) / f"random_dinov2_{arch}.pth"
            torch.save(model.state_dict(), path)
            del model
            note = ("RANDOM weights (no dinov2_" + arch + " checkpoint found: throughput only, "
                    "the vectors mean nothing)")  # fmt: skip
        rng = np.random.default_rng(0)
        ims = [rng.integers(0, 256, (image_size, image_size, 3), dtype=np.uint8)
               for _ in range(images)]  # fmt: skip
        rows, vecs = [], {}
        for dev in devices:
            ext = get_extractor(f"dinov2_{arch}", weights=path, device=dev, image_size=image_size)
            n = images if dev != "cpu" else min(cpu_images, images)
            ext.extract(ims[:batch], batch_size=batch)  # warm-up (cuDNN autotune, allocations)
            t = time.perf_counter()
            vecs[dev] = ext.extract(ims[:n], batch_size=batch)
            secs = time.perf_counter() - t
            rows.append({"check": f"dinov2_{arch} {dev}", "ok": True, "images": n,
                         "images_per_s": n / secs, "batch": batch, "size": image_size,
                         "weights": note})  # fmt: skip
            del ext
        if len(devices) == 2:
            m = min(len(v) for v in vecs.values())
            a, b = (vecs[d][:m] for d in devices)
            cos = float((a * b).sum(1).min())
            rows.append({"check": f"dinov2_{arch} {devices[0]} vs {devices[1]} descriptors",
                         "ok": cos >= TOL["dinov2_min_cosine"], "min_cosine": cos})  # fmt: skip
    return rows


# -- 4. end to end ------------------------------------------------------------------------------
def end_to_end(views: int = 24, tiles: int = 20, extractor: str = "offline") -> list[Row]:
    import inspect

    import torch

    root = Path(tempfile.mkdtemp(prefix="gpu-check-e2e-"))
    os.environ.update(GEOLOC_DATA_DIR=str(root / "data"), GEOLOC_DEVICE="cuda",
                      GEOLOC_EXTRACTOR=extractor)  # fmt: skip
    from service.config import get_settings
    from service.db import upgrade_database
    from service.jobs.gallery import index_gallery, open_gallery
    from worker import pipeline
    from worker.localize import reconstruction
    from worker.synth import SynthConfig, make_dataset

    get_settings.cache_clear()
    settings = get_settings()
    upgrade_database(settings.resolved_database_url)
    t0 = time.perf_counter()
    data = make_dataset(root / "ds", SynthConfig(scenes=1, views=views, size=256,
                                                 distractors=tiles - 1, seed=5))  # fmt: skip
    index_gallery(root / "ds" / "test", "university1652", settings=settings)
    gallery = open_gallery(settings)
    ext = gallery.load_extractor(settings.resolved_device)
    scene = data.scenes[0]
    images = root / "ds" / "test" / "query_drone" / scene.scene_id
    torch.cuda.reset_peak_memory_stats()
    t = time.perf_counter()
    cfg = pipeline.PipelineConfig.from_options({"preset": "paper", "views": views})
    res = pipeline.localize_scene(images, root / "work", cfg, gallery=gallery, extractor=ext)
    secs = time.perf_counter() - t
    rank = next((i + 1 for i, r in enumerate(res.ranking) if r.tile_id == scene.scene_id), None)
    wired = "device" in inspect.getsource(reconstruction.train_splats)
    return [{
        # ok: the splat path ran (SfM + training, not a fallback) and a ranking came out.
        "check": "e2e paper preset", "ok": "train_s" in res.timings and bool(res.ranking),
        "seconds": secs, "setup_s": t - t0, "true_tile_rank": rank, "tiles": tiles,
        "timings": res.timings, "notes": res.notes, "extractor": f"{ext.name} on {ext.device}",
        "splat_training": "CUDA (pipeline passes TrainConfig.device)" if wired else
        "CPU: worker/localize/reconstruction.py does not pass TrainConfig.device yet",
        "peak_cuda_mib": torch.cuda.max_memory_allocated() / 2**20,
    }]  # fmt: skip


# -- driver --------------------------------------------------------------------------------------
def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {_fmt(x)}" for k, x in v.items()) + "}"
    return str(v)


def _run(name: str, fn: Callable[[], list[Row]], rows: list[Row]) -> None:
    t = time.perf_counter()
    try:
        got = fn()
    except Exception as exc:  # a failed section is reported, the others still run
        got = [{"check": name, "ok": False, "error": f"{type(exc).__name__}: {exc}",
                "traceback": traceback.format_exc(limit=6)}]  # fmt: skip
    for r in got:
        print(("PASS " if r["ok"] else "FAIL ") + r["check"], flush=True)
        for k, v in r.items():
            if k not in ("check", "ok"):
                print(f"     {k}: {_fmt(v)}", flush=True)
    print(f"     [{name}: {time.perf_counter() - t:.1f} s]", flush=True)
    rows.extend(got)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip", action="append", choices=SECTIONS, default=[],
                    help="Leave a section out (repeatable).")  # fmt: skip
    ap.add_argument("--json", type=Path, default=None, help="Also write the rows here.")
    ap.add_argument("--e2e-extractor", default="offline",
                    help="Gallery extractor of the e2e section (e.g. dinov2_vitb14 if fetched).")
    args = ap.parse_args(argv)

    msg = no_cuda_message()
    if msg:
        print(msg, file=sys.stderr)
        return 2
    import torch

    t = time.perf_counter()
    try:
        import gsplat
    except ImportError as exc:
        print(f"gpu_check: NOT RUN - gsplat is not installed ({exc}). Install the GPU extra: "
              f"pip install -e '.[gpu]' ({GSPLAT_REQUIREMENT}); it needs the CUDA toolkit "
              "(nvcc) matching torch's CUDA to compile its kernels on first use.",
              file=sys.stderr)  # fmt: skip
        return 3
    print(f"device: {torch.cuda.get_device_name()}; torch {torch.__version__} (CUDA "
          f"{torch.version.cuda}); gsplat {getattr(gsplat, '__version__', '?')} "
          f"(import {time.perf_counter() - t:.1f} s)")  # fmt: skip
    print(f"tolerances: {_fmt(TOL)}")
    from service.config import get_settings

    weights_dir = get_settings().weights_dir
    rows: list[Row] = []
    t0 = time.perf_counter()
    # A first tiny gsplat call compiles/loads its kernels outside the timed sections.
    t = time.perf_counter()
    _run("gsplat warm-up", lambda: [{"check": "gsplat warm-up", "ok": True, "visible":
         raster_parity(n=50, size=(32, 32))[0]["visible"]}], rows)  # fmt: skip
    print(f"     (first gsplat rasterization, any kernel build included: "
          f"{time.perf_counter() - t:.1f} s)")  # fmt: skip
    sections: dict[str, Callable[[], list[Row]]] = {
        "raster": raster_parity,
        "train": train_speed,
        "dinov2": lambda: dinov2_throughput(weights_dir=weights_dir),
        "e2e": lambda: end_to_end(extractor=args.e2e_extractor),
    }
    for name, fn in sections.items():
        if name not in args.skip:
            _run(name, fn, rows)
    failed = [r["check"] for r in rows if not r["ok"]]
    print(f"total {time.perf_counter() - t0:.1f} s; "
          + (f"FAILED: {', '.join(failed)}" if failed else "all checks passed"))  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2, default=str))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
