"""3D Gaussian Splatting trainer (Kerbl et al. 2023) on top of ``rasterize``.

L1 + D-SSIM loss, Adam with the paper's per-parameter learning rates, adaptive density control
(clone / split / prune, periodic opacity reset) and progressive SH degree. The paper's schedule is
defined for 7k/30k iterations; here every interval is scaled by ``iterations / 7000`` (the
paper's 7k run), so short CPU runs densify at the same relative points of training.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from worker.splat.cameras import camera_centre
from worker.splat.losses import SSIM, l1_dssim
from worker.splat.model import GaussianModel
from worker.splat.rasterization import Backend, CameraModel, rasterize
from worker.splat.rotations import quat_to_rotmat
from worker.splat.sh import num_sh_bases, sh_colors

ProgressFn = Callable[[int, float, int], None]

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
    # torch intra-op threads while training (restored afterwards). The per-iteration torch ops
    # are small; on a busy 2-core machine 2 threads made an iteration 2-6x slower than 1.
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


@dataclass
class _Adam:
    """Adam over a dict of tensors whose rows (Gaussians) get added and removed."""

    params: dict[str, torch.Tensor]
    lrs: dict[str, float]
    eps: float = 1e-15
    betas: tuple[float, float] = (0.9, 0.999)
    t: int = 0
    m: dict[str, torch.Tensor] = field(default_factory=dict)
    v: dict[str, torch.Tensor] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for k, p in self.params.items():
            self.m[k] = torch.zeros_like(p)
            self.v[k] = torch.zeros_like(p)

    @torch.no_grad()
    def step(self) -> None:
        self.t += 1
        b1, b2 = self.betas
        bc1 = 1.0 - b1**self.t
        bc2 = math.sqrt(1.0 - b2**self.t)
        for k, p in self.params.items():
            g = p.grad
            if g is None:
                continue
            m, v = self.m[k], self.v[k]
            if _fused(p, g, m, v):
                # One parallel pass instead of seven torch ops over the largest tensors.
                from worker.splat._jit import train_kernels

                f32 = np.float32
                train_kernels().adam_step(
                    p.detach().view(-1).numpy(), g.view(-1).numpy(), m.view(-1).numpy(),
                    v.view(-1).numpy(), f32(b1), f32(b2), f32(self.lrs[k] / bc1), f32(bc2),
                    f32(self.eps),
                )  # fmt: skip
            else:
                m.mul_(b1).add_(g, alpha=1.0 - b1)
                v.mul_(b2).addcmul_(g, g, value=1.0 - b2)
                p.addcdiv_(m, v.sqrt().div_(bc2).add_(self.eps), value=-self.lrs[k] / bc1)
            p.grad = None

    def edit(self, keep: torch.Tensor | None, new: dict[str, torch.Tensor] | None) -> None:
        """Keep rows ``keep`` (bool mask) and append ``new`` rows with zero moments."""
        for k in list(self.params):
            p, m, v = self.params[k].detach(), self.m[k], self.v[k]
            if keep is not None:
                p, m, v = p[keep], m[keep], v[keep]
            if new is not None:
                extra = new[k].detach()
                p = torch.cat([p, extra])
                m = torch.cat([m, torch.zeros_like(extra)])
                v = torch.cat([v, torch.zeros_like(extra)])
            self.params[k] = p.contiguous().requires_grad_(True)
            self.m[k], self.v[k] = m.contiguous(), v.contiguous()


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


def _fused(*ts: torch.Tensor) -> bool:
    return all(
        t.device.type == "cpu" and t.dtype == torch.float32 and t.is_contiguous() for t in ts
    )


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
) -> GaussianModel:
    """Optimise ``init`` (not modified) on ``views``; returns the trained model.

    ``progress(iteration, loss, num_gaussians)`` is called every ``config.log_every`` iterations.
    """
    cfg = config or TrainConfig()
    threads = torch.get_num_threads()
    if cfg.torch_threads is not None:
        torch.set_num_threads(cfg.torch_threads)
    try:
        return _train(views, init, cfg, progress)
    finally:
        torch.set_num_threads(threads)


def _train(
    views: list[TrainView], init: GaussianModel, cfg: TrainConfig, progress: ProgressFn | None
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
    stats = _DensifyStats(adam.params["means"].shape[0], dev)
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
                    _densify_and_prune(adam, cfg, extent, stats.grad_accum, stats.denom,
                                       stats.max_radii, prune_big, gen, max_gaussians)  # fmt: skip
                    stats.reset(adam.params["means"].shape[0])
                if it % sched["opacity_reset_interval"] == 0:
                    _reset_opacity(adam)
        if progress is not None and (it % cfg.log_every == 0 or it == cfg.iterations):
            progress(it, float(loss.detach()), int(adam.params["means"].shape[0]))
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
               dev: torch.device) -> _Adam:
    """Adam over a copy of the model's parameters (SH cut to the config's degree)."""
    k_max = num_sh_bases(cfg.sh_degree)
    params = {k: _to(p.detach().clone().float(), dev) for k, p in init.params().items()}
    params["sh_rest"] = params["sh_rest"][:, : k_max - 1]
    adam = _Adam(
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


class _DensifyStats:
    """Per-Gaussian view-space gradient norms, visibility counts and largest screen radii
    since the last densification."""

    def __init__(self, n: int, dev: torch.device) -> None:
        self.dev = dev
        self.reset(n)

    def reset(self, n: int) -> None:
        self.grad_accum = torch.zeros(n, device=self.dev)
        self.denom = torch.zeros(n, device=self.dev)
        self.max_radii = torch.zeros(n, device=self.dev)

    def add(self, info: dict[str, Any], view: TrainView) -> None:
        means2d = info["means2d"]
        if means2d.grad is None:
            return
        radii = info["radii"].reshape(-1).to(torch.float32)
        vis = radii > 0
        # Pixel -> NDC gradient (x W/2, H/2), the units of the paper's threshold.
        g2 = means2d.grad.reshape(-1, 2)
        scale = torch.tensor([view.width * 0.5, view.height * 0.5], device=self.dev)
        gnorm = (g2 * scale).norm(dim=1)
        self.grad_accum += torch.where(vis, gnorm, 0.0)
        self.denom += vis.to(torch.float32)
        self.max_radii = torch.maximum(self.max_radii, radii / max(view.width, view.height))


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


def _reset_opacity(adam: _Adam) -> None:
    """Clamp opacities to <= 0.01 so that densification can re-decide what is needed."""
    lo = adam.params["logit_opacities"].detach()
    cap = math.log(0.01 / 0.99)
    adam.params["logit_opacities"] = torch.clamp_max(lo, cap).contiguous().requires_grad_(True)
    adam.m["logit_opacities"].zero_()
    adam.v["logit_opacities"].zero_()


def _densify_and_prune(
    adam: _Adam,
    cfg: TrainConfig,
    extent: float,
    grad_accum: torch.Tensor,
    denom: torch.Tensor,
    max_radii: torch.Tensor,
    prune_big: bool,
    gen: torch.Generator,
    max_gaussians: int,
) -> None:
    p = {k: t.detach() for k, t in adam.params.items()}
    n = p["means"].shape[0]
    grads = torch.where(denom > 0, grad_accum / denom.clamp_min(1.0), 0.0)
    scales = torch.exp(p["log_scales"])
    smax = scales.max(dim=1).values
    high = grads >= cfg.densify_grad_threshold
    budget = max_gaussians - n
    if int(high.sum()) > max(budget, 0):  # over the cap: grow only the strongest candidates
        keep_k = max(budget, 0)
        top = torch.zeros(n, dtype=torch.bool, device=grads.device)
        if keep_k:
            top[torch.topk(torch.where(high, grads, -1.0), keep_k).indices] = True
        high &= top
    small = smax <= cfg.percent_dense * extent
    clone = high & small
    split = high & ~small

    new: dict[str, torch.Tensor] = {k: t[clone] for k, t in p.items()}
    if bool(split.any()):
        # Two samples drawn from the parent Gaussian, each 1/1.6 of its size (3DGS).
        ns = int(split.sum())
        std = scales[split].repeat(2, 1)
        local = torch.randn(ns * 2, 3, generator=gen).to(std.device) * std
        rot = quat_to_rotmat(p["quats"][split]).repeat(2, 1, 1)
        children = {k: t[split].repeat(2, *([1] * (t.ndim - 1))) for k, t in p.items()}
        children["means"] = (rot @ local[..., None])[..., 0] + p["means"][split].repeat(2, 1)
        children["log_scales"] = torch.log(std / (0.8 * 2))
        new = {k: torch.cat([new[k], children[k]]) for k in new}

    # Prune the split parents, transparent Gaussians and (after the first reset) huge ones.
    opac = torch.sigmoid(torch.cat([p["logit_opacities"], new["logit_opacities"]]))
    prune = opac < cfg.prune_opacity
    prune[:n] |= split
    if prune_big:
        big = torch.cat([smax, torch.exp(new["log_scales"]).max(dim=1).values]) > 0.1 * extent
        if cfg.prune_screen_fraction is not None:
            big[:n] |= max_radii > cfg.prune_screen_fraction
        prune |= big
    adam.edit(None, new)
    if bool(prune.any()):
        adam.edit(~prune, None)
