"""3D Gaussian Splatting trainer (Kerbl et al. 2023) on top of ``rasterize``.

L1 + D-SSIM loss, Adam with the paper's per-parameter learning rates, adaptive density control
(clone / split / prune, periodic opacity reset; ``worker.splat.density``) and progressive SH
degree. The paper's schedule is
defined for 7k/30k iterations; here every interval is scaled by ``iterations / 7000`` (the
paper's 7k run), so short CPU runs densify at the same relative points of training.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from worker.splat.cameras import camera_centre
from worker.splat.density import Adam, DensifyStats, densify_and_prune, reset_opacity
from worker.splat.losses import SSIM, l1_dssim
from worker.splat.model import GaussianModel
from worker.splat.rasterization import Backend, CameraModel, rasterize
from worker.splat.sh import num_sh_bases, sh_colors

ProgressFn = Callable[[int, float, int], None]
# Asked every ``TrainConfig.stop_check_every`` steps once densification is over, with the step
# and the model so far: True ends training there (the pipeline's: its top-down view stopped
# changing, worker/localize/reconstruction.py).
StopFn = Callable[[int, "GaussianModel"], bool]

# Both chosen by measurement with bench/train.py (bench/README.md, "Splat training"): past
# 2000 steps densification has long finished and the paper's 7000 cost ~3.5x for little gain.
DEFAULT_ITERATIONS = 2000
# Gaussian budget per training-image pixel: rendering cost grows with the count, and
# densification settles well above this if unbounded for a small gain in held-out PSNR.
GAUSSIANS_PER_PIXEL = 0.4


@dataclass
class TrainView:
    """One posed training image."""

    image: torch.Tensor | np.ndarray  # [H, W, 3] float32 in 0..1
    viewmat: torch.Tensor  # [4, 4] world-to-camera (OpenCV)
    K: torch.Tensor  # [3, 3]
    width: int
    height: int
    camera_model: CameraModel = "pinhole"
    # [H, W] or [H, W, 1] coverage of the image (1: scene); only used with random backgrounds.
    alpha: torch.Tensor | np.ndarray | None = None


@dataclass
class TrainConfig:
    iterations: int = DEFAULT_ITERATIONS
    sh_degree: int = 3  # maximum, reached progressively
    lambda_dssim: float = 0.2
    lr_means: float = 1.6e-4  # times the scene extent, decayed exponentially to lr_means_final
    lr_means_final: float = 1.6e-6
    lr_sh_dc: float = 2.5e-3
    lr_sh_rest: float = 2.5e-3 / 20
    lr_opacity: float = 0.05  # on logits
    lr_scales: float = 5e-3  # on log-scales
    lr_quats: float = 1e-3
    densify_grad_threshold: float = 2e-4  # mean NDC-space gradient norm of the 2D mean
    percent_dense: float = 0.01  # clone below, split above this fraction of the scene extent
    # None: the paper's 7k-iteration value scaled by iterations / 7000.
    densify_from: int | None = None  # paper 500
    densify_until: int | None = None  # default: half of the run
    densify_interval: int | None = None  # paper 100 (floor 20)
    opacity_reset_interval: int | None = None  # paper 3000
    sh_degree_interval: int | None = None  # paper 1000
    prune_opacity: float = 0.005
    # After the first opacity reset also prune Gaussians whose 2D radius exceeded this fraction
    # of the image size (3DGS uses 20 px on ~1000 px images), or wider than 0.1 x extent.
    prune_screen_fraction: float | None = 0.1
    # None: GAUSSIANS_PER_PIXEL x the mean training-image pixel count (a CPU budget).
    max_gaussians: int | None = None
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    random_background: bool = False
    scene_extent: float | None = None  # None: 1.1 x radius of the camera centres (3DGS)
    seed: int = 0
    backend: Backend = "auto"
    # Where the optimisation runs: "cpu" (the compiled kernels; the tested default), "cuda" /
    # "cuda:N" (gsplat's CUDA rasterizer, torch ops elsewhere; an error without CUDA) or "auto"
    # (CUDA when available). Views and the initial model may live anywhere; the trained model
    # comes back on the CPU either way, so its .ply and renders are the same as a CPU run's.
    device: str = "cpu"
    log_every: int = 1  # progress callback period (iterations)
    stop_check_every: int = 25  # period of the ``stop`` callback (iterations)
    # torch intra-op threads while training (restored afterwards). With 2 on 2 cores an
    # iteration was 2-6x slower than with 1: after each of its small ops libgomp's worker spins
    # for milliseconds on a core the rasterizer's and numba's threads need (bench/README.md,
    # "torch's spinning threads").
    torch_threads: int | None = 1

    def resolved(self) -> dict[str, int]:
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if not 0 <= self.sh_degree <= 3:
            raise ValueError(f"sh_degree must be 0..3, got {self.sh_degree}")
        s = self.iterations / 7000.0

        def pick(v: int | None, paper: float, floor: int = 1) -> int:
            return int(v) if v is not None else max(floor, round(paper * s))

        return {
            "densify_from": pick(self.densify_from, 500),
            "densify_until": pick(self.densify_until, 3500),
            "densify_interval": pick(self.densify_interval, 100, 20),
            "opacity_reset_interval": pick(self.opacity_reset_interval, 3000, 20),
            "sh_degree_interval": pick(self.sh_degree_interval, 1000),
        }


def resolve_device(device: str) -> torch.device:
    """``TrainConfig.device`` as a torch device; ``ValueError`` for CUDA without CUDA."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"device must be 'cpu', 'cuda', 'cuda:N' or 'auto', got {device!r}") from exc
    if dev.type == "cpu":
        return dev
    if dev.type != "cuda":
        raise ValueError(f"device must be 'cpu', 'cuda', 'cuda:N' or 'auto', got {device!r}")
    if not torch.cuda.is_available():
        build = "without CUDA" if torch.version.cuda is None else f"with CUDA {torch.version.cuda}"
        raise ValueError(
            f"splat training on {device!r} requested, but CUDA is not available (torch "
            f"{torch.__version__} built {build}, {torch.cuda.device_count()} GPU(s) visible); "
            "use device='cpu' (GEOLOC_DEVICE=cpu) or install a CUDA build of torch"
        )
    if dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ValueError(f"{device!r}: only {torch.cuda.device_count()} CUDA device(s) visible")
    return dev


def _to(t: torch.Tensor, dev: torch.device) -> torch.Tensor:
    """``t`` on ``dev``: unchanged on the CPU (its numerics stay those of the CPU path), float32
    and contiguous on CUDA (what gsplat takes)."""
    if dev.type == "cpu":
        return t.to(dev)
    return t.to(dev, torch.float32).contiguous()


def resolve_max_gaussians(cfg: TrainConfig, views: list[TrainView]) -> int:
    """``cfg.max_gaussians``, or the per-pixel default budget for these views."""
    if cfg.max_gaussians is not None:
        if cfg.max_gaussians < 1:
            raise ValueError(f"max_gaussians must be >= 1, got {cfg.max_gaussians}")
        return int(cfg.max_gaussians)
    pixels = sum(v.width * v.height for v in views) / max(1, len(views))
    return max(1000, round(GAUSSIANS_PER_PIXEL * pixels))


def scene_extent(views: list[TrainView]) -> float:
    """1.1 x the largest distance of a camera centre from their mean (3DGS)."""
    centres = torch.stack([camera_centre(v.viewmat.to(torch.float64)) for v in views])
    radius = float((centres - centres.mean(0)).norm(dim=1).max())
    return 1.1 * radius if radius > 0 else 1.0


def _as_image(x: torch.Tensor | np.ndarray, name: str, h: int, w: int, c: int) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x)
    t = t.to(torch.float32)
    if t.ndim == 2:
        t = t[..., None]
    if t.shape != (h, w, c):
        raise ValueError(f"{name} must be [{h}, {w}, {c}], got {list(t.shape)}")
    return t.contiguous()


def train(
    views: list[TrainView],
    init: GaussianModel,
    config: TrainConfig | None = None,
    progress: ProgressFn | None = None,
    stop: StopFn | None = None,
) -> GaussianModel:
    """Optimise ``init`` (not modified) on ``views``; returns the trained model.

    ``progress(iteration, loss, num_gaussians)`` is called every ``config.log_every`` iterations
    and at the last one; ``stop(iteration, model)`` every ``config.stop_check_every`` iterations
    after densification, until it answers True (the last ``progress`` call says where it ended).
    """
    cfg = config or TrainConfig()
    if cfg.stop_check_every < 1:
        raise ValueError(f"stop_check_every must be >= 1, got {cfg.stop_check_every}")
    threads = torch.get_num_threads()
    if cfg.torch_threads is not None:
        torch.set_num_threads(cfg.torch_threads)
    try:
        return _train(views, init, cfg, progress, stop)
    finally:
        torch.set_num_threads(threads)


def _train(
    views: list[TrainView], init: GaussianModel, cfg: TrainConfig, progress: ProgressFn | None,
    stop: StopFn | None = None,
) -> GaussianModel:
    sched = cfg.resolved()
    dev = _check_training(views, init, cfg)
    gen = torch.Generator().manual_seed(cfg.seed)  # on the CPU: same draws on every device
    extent = cfg.scene_extent or scene_extent(views)
    max_gaussians = resolve_max_gaussians(cfg, views)
    ssim = SSIM().to(dev)
    data = _Targets(views, cfg, ssim, dev)
    lr_means0, lr_means1 = cfg.lr_means * extent, cfg.lr_means_final * extent
    adam = _optimizer(init, cfg, lr_means0, dev)
    stats = DensifyStats(adam.params["means"].shape[0], dev)
    degree = min(init.sh_degree, cfg.sh_degree)
    order = _ViewOrder(len(views), gen)

    for it in range(1, cfg.iterations + 1):
        frac = (it - 1) / max(1, cfg.iterations - 1)
        adam.lrs["means"] = math.exp((1 - frac) * math.log(lr_means0) + frac * math.log(lr_means1))
        if it % sched["sh_degree_interval"] == 0 and degree < cfg.sh_degree:
            degree += 1
        vi = order.next()
        loss, info = _render_loss(adam.params, data, vi, degree, cfg, ssim, gen)
        with torch.no_grad():
            densifying = it < sched["densify_until"]
            if densifying:
                stats.add(info, views[vi])
            adam.step()
            if densifying:
                if it > sched["densify_from"] and it % sched["densify_interval"] == 0:
                    prune_big = it > sched["opacity_reset_interval"]
                    densify_and_prune(adam, cfg, extent, stats.grad_accum, stats.denom,
                                       stats.max_radii, prune_big, gen, max_gaussians)  # fmt: skip
                    stats.reset(adam.params["means"].shape[0])
                if it % sched["opacity_reset_interval"] == 0:
                    reset_opacity(adam)
        ends = it == cfg.iterations or (
            stop is not None and it >= sched["densify_until"] and it % cfg.stop_check_every == 0
            and it < cfg.iterations and stop(it, _to_model(adam.params, init, degree)))
        if progress is not None and (it % cfg.log_every == 0 or ends):
            progress(it, float(loss.detach()), int(adam.params["means"].shape[0]))
        if ends:
            break
    return _to_model(adam.params, init, degree)


def _check_training(views: list[TrainView], init: GaussianModel, cfg: TrainConfig) -> torch.device:
    """The device to train on, once views, model and backend are known to fit together."""
    if not views:
        raise ValueError("need at least one training view")
    if init.max_sh_degree < cfg.sh_degree:
        raise ValueError(
            f"model stores SH up to degree {init.max_sh_degree}, config asks for {cfg.sh_degree}"
        )
    dev = resolve_device(cfg.device)
    if dev.type != "cpu" and cfg.backend == "cpu":
        raise ValueError(f"backend 'cpu' cannot train on {dev}; use backend 'auto' or 'gsplat'")
    if dev.type == "cuda" and cfg.backend in ("auto", "gsplat"):
        import importlib.util

        if importlib.util.find_spec("gsplat") is None:
            from worker.splat._gsplat import GSPLAT_REQUIREMENT

            raise ValueError(
                f"splat training on {dev} uses gsplat, which is not installed: pip install "
                f"'{GSPLAT_REQUIREMENT}' (pip install -e '.[gpu]'), or train on the CPU "
                "(device='cpu', GEOLOC_DEVICE=cpu)"
            )
    return dev


class _Targets:
    """The training images on the device, their coverage masks, cameras and, for fixed
    targets, their SSIM window statistics (computed once)."""

    def __init__(self, views: list[TrainView], cfg: TrainConfig, ssim: SSIM,
                 dev: torch.device) -> None:
        self.views = views
        self.images = [_to(_as_image(v.image, "view.image", v.height, v.width, 3), dev)
                       for v in views]
        self.masks = [
            None if v.alpha is None
            else _to(_as_image(v.alpha, "view.alpha", v.height, v.width, 1), dev)
            for v in views
        ]
        self.cams = [(_to(v.viewmat, dev), _to(v.K, dev)) for v in views]
        self.stats = [None if cfg.random_background and m is not None else ssim.target_stats(t)
                      for t, m in zip(self.images, self.masks, strict=False)]  # fmt: skip
        self.background = torch.tensor(cfg.background, dtype=torch.float32, device=dev)


def _optimizer(init: GaussianModel, cfg: TrainConfig, lr_means: float,
               dev: torch.device) -> Adam:
    """Adam over a copy of the model's parameters (SH cut to the config's degree)."""
    k_max = num_sh_bases(cfg.sh_degree)
    params = {k: _to(p.detach().clone().float(), dev) for k, p in init.params().items()}
    params["sh_rest"] = params["sh_rest"][:, : k_max - 1]
    adam = Adam(
        params,
        {
            "means": lr_means,
            "quats": cfg.lr_quats,
            "log_scales": cfg.lr_scales,
            "logit_opacities": cfg.lr_opacity,
            "sh_dc": cfg.lr_sh_dc,
            "sh_rest": cfg.lr_sh_rest,
        },
    )
    adam.edit(None, None)  # makes every tensor a fresh leaf that requires grad
    return adam


class _ViewOrder:
    """The training views in a fresh random order each epoch."""

    def __init__(self, n: int, gen: torch.Generator) -> None:
        self.n, self.gen = n, gen
        self.order = torch.randperm(n, generator=gen)
        self.pos = 0

    def next(self) -> int:
        if self.pos == self.n:
            self.order = torch.randperm(self.n, generator=self.gen)
            self.pos = 0
        self.pos += 1
        return int(self.order[self.pos - 1])


def _render_loss(p: dict[str, torch.Tensor], data: _Targets, vi: int, degree: int,
                 cfg: TrainConfig, ssim: SSIM,
                 gen: torch.Generator) -> tuple[torch.Tensor, dict[str, Any]]:
    """Render view ``vi``, and backpropagate its L1 + D-SSIM loss; the loss and the render's
    info (screen-space means with their gradient retained, radii)."""
    view, (viewmat, K), gt = data.views[vi], data.cams[vi], data.images[vi]
    bg = torch.rand(3, generator=gen).to(gt.device) if cfg.random_background else data.background
    mask = data.masks[vi]
    if cfg.random_background and mask is not None:
        gt = gt * mask + (1.0 - mask) * bg
    colors = sh_colors(p["sh_dc"], p["sh_rest"], p["means"], viewmat, degree,
                       view.camera_model)  # fmt: skip
    image, _, info = rasterize(
        p["means"],
        p["quats"],
        torch.exp(p["log_scales"]),
        torch.sigmoid(p["logit_opacities"]),
        colors,
        viewmat,
        K,
        view.width,
        view.height,
        camera_model=view.camera_model,
        background=bg,
        backend=cfg.backend,
    )
    if info["means2d"].requires_grad:
        info["means2d"].retain_grad()
    loss = l1_dssim(image, gt, cfg.lambda_dssim, ssim, data.stats[vi])
    loss.backward()
    return loss, info


def _to_model(params: dict[str, torch.Tensor], init: GaussianModel,
              degree: int) -> GaussianModel:
    p = {k: t.detach().cpu() for k, t in params.items()}  # a no-op on the CPU
    sh_rest = p["sh_rest"]
    if sh_rest.shape[1] < init.sh_rest.shape[1]:  # keep the caller's SH layout
        pad = torch.zeros(sh_rest.shape[0], init.sh_rest.shape[1] - sh_rest.shape[1], 3)
        sh_rest = torch.cat([sh_rest, pad], dim=1)
    return GaussianModel(
        means=p["means"],
        quats=p["quats"],
        log_scales=p["log_scales"],
        logit_opacities=p["logit_opacities"],
        sh_dc=p["sh_dc"],
        sh_rest=sh_rest,
        sh_degree=degree,
    )
