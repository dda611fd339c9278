"""CUDA backend: maps ``rasterize`` onto ``gsplat.rasterization`` (imported on first use)."""

from __future__ import annotations

from typing import Any

import torch

from worker.splat.constants import EPS2D, TILE
from worker.splat.rasterization import RasterInputs

# The version this backend is written against (pyproject.toml's [gpu] extra pins the same).
GSPLAT_REQUIREMENT = "gsplat==1.5.3"


def rasterize_gsplat(x: RasterInputs) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
    try:
        import gsplat
    except ImportError as exc:
        raise RuntimeError(
            f"backend 'gsplat' (chosen for CUDA tensors) needs the gsplat package: "
            f"pip install '{GSPLAT_REQUIREMENT}' (the project's [gpu] extra: pip install -e "
            "'.[gpu]'), or pass CPU tensors / backend='cpu' (GEOLOC_DEVICE=cpu)"
        ) from exc
    colors_out, alphas, meta = gsplat.rasterization(
        x.means, x.quats, x.scales, x.opacities, x.colors, x.viewmat[None], x.K[None], x.width,
        x.height,
        near_plane=x.near_plane,
        eps2d=EPS2D,
        tile_size=TILE,
        packed=False,  # keeps means2d/radii per Gaussian, as the other backends report them
        rasterize_mode="classic",
        render_mode="RGB",
        camera_model="ortho" if x.ortho else "pinhole",
    )
    radii = meta["radii"][0]
    if radii.ndim == 2:  # gsplat >= 1.5 reports per-axis radii
        radii = radii.amax(dim=-1)
    info = {
        # gsplat's own [1, N, 2] tensor, so that retain_grad() on it sees the gradient.
        "means2d": meta["means2d"],
        "conics": meta["conics"][0],
        "depths": meta["depths"][0],
        "radii": radii.to(torch.int32),
        "n_isect": int(meta["isect_ids"].numel()) if "isect_ids" in meta else -1,
    }
    return colors_out[0], alphas[0], info
