"""Public entry point of the Gaussian-splat rasterizer."""

from __future__ import annotations

from typing import Any, Literal, NamedTuple

import numpy as np
import torch

CameraModel = Literal["pinhole", "ortho"]
Backend = Literal["auto", "cpu", "torch", "gsplat"]
_CAMERA_MODELS = ("pinhole", "ortho")
_BACKENDS = ("auto", "cpu", "torch", "gsplat")


class RasterInputs(NamedTuple):
    """What every backend receives from ``rasterize``: validated, contiguous, on one device
    (shapes as in ``rasterize``; ``ortho`` is the camera model as a flag)."""

    means: torch.Tensor
    quats: torch.Tensor
    scales: torch.Tensor
    opacities: torch.Tensor
    colors: torch.Tensor
    viewmat: torch.Tensor
    K: torch.Tensor
    width: int
    height: int
    ortho: bool
    near_plane: float


def tile_info(
    means2d: torch.Tensor, conics: torch.Tensor, depths: torch.Tensor, radii: torch.Tensor,
    rects: torch.Tensor, n_isect: int,
) -> dict[str, Any]:
    """The ``info`` dict of the tile-based backends (compiled CPU and the torch reference)."""
    return {"means2d": means2d, "conics": conics, "depths": depths, "radii": radii,
            "tile_rects": rects, "n_isect": n_isect}


def _check(
    name: str, t: object, shape: tuple[int | None, ...], device: torch.device | None = None
) -> torch.Tensor:
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if not t.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got {t.dtype}")
    want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
    if t.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape, strict=False)):
        raise ValueError(f"{name} must have shape {want}, got {list(t.shape)}")
    if device is not None and t.device != device:
        raise ValueError(f"{name} is on {t.device}, expected {device} like means")
    return t.contiguous()


def rasterize(
    means: torch.Tensor,  # [N, 3]
    quats: torch.Tensor,  # [N, 4]
    scales: torch.Tensor,  # [N, 3]
    opacities: torch.Tensor,  # [N]
    colors: torch.Tensor,  # [N, D]
    viewmat: torch.Tensor,  # [4, 4]
    K: torch.Tensor,  # [3, 3]
    width: int,
    height: int,
    camera_model: CameraModel = "pinhole",
    background: torch.Tensor | None = None,  # [D]
    backend: Backend = "auto",
    near_plane: float = 0.01,
) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
    """Render 3D Gaussians into one camera (tile-based 3DGS rasterization, like gsplat's).

    Args:
        means: [N, 3] world-space centres.
        quats: [N, 4] rotations (w, x, y, z); normalised internally, need not be unit.
        scales: [N, 3] linear standard deviations along the rotated axes.
        opacities: [N] in [0, 1].
        colors: [N, D] per-Gaussian colour (D = 3 for RGB, any D >= 1 works). For view-dependent
            colour evaluate spherical harmonics first with ``worker.splat.sh.sh_to_colors``.
        viewmat: [4, 4] world-to-camera, OpenCV axes (x right, y down, z forward).
        K: [3, 3] intrinsics. ``pinhole``: u = fx x / z + cx, v = fy y / z + cy.
            ``ortho``: fx, fy are pixels per world unit, u = fx x + cx, v = fy y + cy (no division
            by depth; depth only orders the Gaussians).
        width, height: image size in pixels; pixel (x, y) has its centre at (x + 0.5, y + 0.5).
        camera_model: "pinhole" or "ortho".
        background: optional [D] colour composited as image + (1 - alpha) * background.
        backend: "auto" (gsplat for CUDA tensors, the compiled CPU kernels otherwise), "cpu",
            "gsplat", or "torch" (the slow pure-PyTorch reference, float64 capable).
        near_plane: Gaussians with camera depth z < near_plane are culled (both models).

    Returns:
        image: [H, W, D], alpha: [H, W, 1], and ``info``, a dict with
        ``means2d`` [N, 2] projected centres in pixels (a non-leaf tensor of the graph: call
        ``info["means2d"].retain_grad()`` before ``backward()`` to read the screen-space gradient
        used by 3DGS densification; the gsplat backend gives gsplat's [1, N, 2] tensor),
        ``radii`` [N] int32 3-sigma pixel radius (0: culled), ``depths`` [N] camera z,
        ``conics`` [N, 3] inverse 2D covariance (A, B, C), ``n_visible`` and ``n_isect``
        (tile-Gaussian pairs).

    Gaussians are culled behind ``near_plane`` and when their 3-sigma box misses the image.
    Each pixel composites its tile's Gaussians front to back with
    alpha = min(0.99, opacity * exp(-0.5 d^T Sigma2D^-1 d)), skipping alpha < 1/255 and stopping
    before transmittance would drop below 1e-4; Sigma2D is the EWA projection of the 3D
    covariance plus 0.3 px^2. Differentiable w.r.t. means, quats, scales, opacities and colors.

    On CPU the compiled kernels run their own threads: with torch's intra-op threads on the
    same cores (``torch.get_num_threads() > 1``), each torch op around a call (the loss,
    autograd's) leaves libgomp's workers spinning for milliseconds, and a forward + backward
    takes ~2x as long (bench/README.md, "torch's spinning threads"). Train with
    ``torch.set_num_threads(1)`` (the trainer's default, ``TrainConfig.torch_threads``) or set
    ``OMP_WAIT_POLICY=PASSIVE`` before torch is imported.

    Raises:
        ValueError: on malformed arguments (shapes, dtypes, devices, sizes, option names).
    """
    inputs, background = _validate(
        means, quats, scales, opacities, colors, viewmat, K, width, height, camera_model,
        background, backend, near_plane,
    )
    image, alpha, info = _backend(backend, inputs.means.device)(inputs)
    radii = info["radii"]
    info["n_visible"] = int(  # numpy's count is ~5x faster than torch's on CPU tensors
        np.count_nonzero(radii.numpy() > 0) if radii.device.type == "cpu" else (radii > 0).sum()
    )
    info["width"] = width
    info["height"] = height
    if background is not None:
        image = image + (1.0 - alpha) * background.to(image.dtype)
    return image, alpha, info


def _validate(
    means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor, opacities: torch.Tensor,
    colors: torch.Tensor, viewmat: torch.Tensor, K: torch.Tensor, width: int, height: int,
    camera_model: str, background: torch.Tensor | None, backend: str, near_plane: float,
) -> tuple[RasterInputs, torch.Tensor | None]:
    """The one validation point of ``rasterize``: the backends' inputs and the background
    (contiguous), or a ValueError."""
    means = _check("means", means, (None, 3))
    n = means.shape[0]
    dev = means.device
    quats = _check("quats", quats, (n, 4), dev)
    scales = _check("scales", scales, (n, 3), dev)
    opacities = _check("opacities", opacities, (n,), dev)
    colors = _check("colors", colors, (n, None), dev)
    if colors.shape[1] < 1:
        raise ValueError("colors must have at least one channel")
    viewmat = _check("viewmat", viewmat, (4, 4), dev)
    K = _check("K", K, (3, 3), dev)
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise ValueError(f"{name} must be a positive int, got {v!r}")
    if camera_model not in _CAMERA_MODELS:
        raise ValueError(f"camera_model must be one of {_CAMERA_MODELS}, got {camera_model!r}")
    if backend not in _BACKENDS:
        raise ValueError(f"backend must be one of {_BACKENDS}, got {backend!r}")
    if not isinstance(near_plane, int | float) or not near_plane > 0:
        raise ValueError(f"near_plane must be a positive number, got {near_plane!r}")
    if background is not None:
        background = _check("background", background, (colors.shape[1],), dev)
    fx, fy = float(K[0, 0]), float(K[1, 1])
    if not (fx > 0 and fy > 0):
        raise ValueError(f"K must have positive fx, fy, got {fx}, {fy}")
    inputs = RasterInputs(means, quats, scales, opacities, colors, viewmat, K, width, height,
                          camera_model == "ortho", float(near_plane))
    return inputs, background


def _backend(backend: str, dev: torch.device) -> Any:
    """The backend's implementation, imported on first use (``auto``: gsplat for CUDA
    tensors, the compiled CPU kernels otherwise)."""
    if backend == "auto":
        backend = "gsplat" if dev.type == "cuda" else "cpu"
    if backend == "cpu":
        if dev.type != "cpu":
            raise ValueError(f"backend 'cpu' needs CPU tensors, got {dev}")
        from worker.splat._cpu import rasterize_cpu

        return rasterize_cpu
    if backend == "torch":
        from worker.splat._torch_impl import rasterize_torch

        return rasterize_torch
    from worker.splat._gsplat import rasterize_gsplat

    return rasterize_gsplat
