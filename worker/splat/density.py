"""Adaptive density control of the 3DGS trainer (Kerbl et al. 2023): clone / split / prune and
the periodic opacity reset, with the Adam whose rows (Gaussians) they add and remove."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from worker.splat.rotations import quat_to_rotmat

if TYPE_CHECKING:
    from worker.splat.trainer import TrainConfig, TrainView


@dataclass
class Adam:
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


def _fused(*ts: torch.Tensor) -> bool:
    return all(
        t.device.type == "cpu" and t.dtype == torch.float32 and t.is_contiguous() for t in ts
    )


class DensifyStats:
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


def reset_opacity(adam: Adam) -> None:
    """Clamp opacities to <= 0.01 so that densification can re-decide what is needed."""
    lo = adam.params["logit_opacities"].detach()
    cap = math.log(0.01 / 0.99)
    adam.params["logit_opacities"] = torch.clamp_max(lo, cap).contiguous().requires_grad_(True)
    adam.m["logit_opacities"].zero_()
    adam.v["logit_opacities"].zero_()


def densify_and_prune(
    adam: Adam,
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
