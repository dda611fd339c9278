"""CPU backend: autograd Functions around the compiled kernels, with numba's as the fallback
(imported lazily, compiled on use).

Compositing, forward and backward (70-80 % of a call), runs in the compiled kernels of
``_composite.cpp`` where ``pip install`` built them and the CPU has AVX2 and FMA (in their
AVX-512 form where it has that too), on their own tile binning (``bin_pairs``: only the pairs
whose ellipse reaches a pixel centre, with the half-rows it reaches), else in numba's
``raster_fwd`` / ``raster_bwd``; projection and its backward (and the tile binning for numba's
compositing) in ``_project.cpp`` where it was built (SIMD over four Gaussians), else in numba's
``project_fwd`` / ``project_bwd`` / ``bin_tiles``. Either gives the same image and gradients to
float rounding (tests/splat/test_composite.py, test_project_kernels.py). ``COMPOSITING`` picks for
both: "auto" (compiled where possible), "numba", or "compiled" (the CPU's widest), "avx2" or
"avx512" (an error where unavailable); bench/raster.py times them.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from types import ModuleType
from typing import Any, Literal

import numpy as np
import torch
from torch.autograd.function import FunctionCtx, once_differentiable

from worker.splat.constants import TILE
from worker.splat.rasterization import RasterInputs, tile_info


def _np(t: torch.Tensor) -> np.ndarray:
    """Zero-copy float32 view for the kernels (copies only if dtype/layout differ)."""
    return t.detach().to(torch.float32).contiguous().numpy()


COMPOSITING: Literal["auto", "numba", "compiled", "avx2", "avx512"] = "auto"
_ISAS = ("avx2", "avx512")  # the values that name the compiled kernels' instruction set
_COMPILED = ("compiled", *_ISAS)  # the values that must not fall back to numba

_compiled: ModuleType | None = None
_compiled_error: str | None = None
_projection_mod: ModuleType | None = None
_projection_error: str | None = None


def compiled_compositing() -> ModuleType | None:
    """The compiled compositing module, or None where it was not built or this CPU cannot run
    it (``compiled_unavailable()`` says why)."""
    global _compiled, _compiled_error
    if _compiled is None and _compiled_error is None:
        try:
            mod = importlib.import_module("worker.splat._composite")
        except ImportError as exc:
            _compiled_error = f"not built ({exc})"
        else:
            if mod.available():
                _compiled = mod
            else:
                _compiled_error = "this CPU lacks AVX2 or FMA"
    return _compiled


def compiled_unavailable() -> str | None:
    compiled_compositing()
    return _compiled_error


def compiled_projection() -> ModuleType | None:
    """The compiled projection and binning module, or None where it was not built
    (``compiled_projection_unavailable()`` says why)."""
    global _projection_mod, _projection_error
    if _projection_mod is None and _projection_error is None:
        try:
            _projection_mod = importlib.import_module("worker.splat._project")
        except ImportError as exc:
            _projection_error = f"not built ({exc})"
    return _projection_mod


def compiled_projection_unavailable() -> str | None:
    compiled_projection()
    return _projection_error


def _projection() -> ModuleType | None:
    """The compiled projection module when ``COMPOSITING`` asks for it, else None (numba)."""
    if COMPOSITING == "numba":
        return None
    mod = compiled_projection()
    if mod is None and COMPOSITING in _COMPILED:
        raise RuntimeError(f"compiled projection kernels unavailable: {_projection_error}")
    return mod


def _compositing() -> ModuleType | None:
    """The compiled module when ``COMPOSITING`` asks for it and it can run, else None (numba)."""
    if COMPOSITING == "numba":
        return None
    mod = compiled_compositing()
    if mod is None and COMPOSITING in _COMPILED:
        raise RuntimeError(f"compiled compositing kernels unavailable: {_compiled_error}")
    if mod is not None and COMPOSITING in _ISAS and COMPOSITING not in mod.isas():
        raise RuntimeError(f"this CPU cannot run the {COMPOSITING} compositing kernels")
    return mod


def _isa() -> str:
    """The compiled kernels' instruction set for ``COMPOSITING``: "best" unless it names one."""
    return COMPOSITING if COMPOSITING in _ISAS else "best"


def _threads() -> int:
    import numba

    from worker.splat._jit import threading_layer

    threading_layer()  # before numba's pool starts, or it starts with numba's default layer
    return int(numba.get_num_threads())


def _kernels() -> Any:
    from worker.splat._jit import kernels

    return kernels()


def _intrinsics(K: torch.Tensor) -> tuple[float, float, float, float]:
    k = K.detach().cpu().tolist()  # one conversion (indexing a tensor costs ~4 us an element)
    return float(k[0][0]), float(k[1][1]), float(k[0][2]), float(k[1][2])


class _Project(torch.autograd.Function):
    @staticmethod
    def forward(ctx: FunctionCtx, means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor,
                viewmat: torch.Tensor, K: torch.Tensor, width: int, height: int,
                near_plane: float, ortho: bool) -> tuple[torch.Tensor, ...]:  # fmt: skip
        """means [N, 3], quats [N, 4], scales [N, 3], viewmat [4, 4], K [3, 3] -> means2d [N, 2],
        conics [N, 3], depths [N], radii [N], tile rects [N, 4]."""
        n = means.shape[0]
        means2d = np.zeros((n, 2), np.float32)
        conics = np.zeros((n, 3), np.float32)
        depths = np.zeros(n, np.float32)
        radii = np.zeros(n, np.int32)
        rects = np.zeros((n, 4), np.int32)
        fx, fy, cx, cy = _intrinsics(K)
        vm = _np(viewmat)
        pj = _projection()
        if n:
            args = (_np(means), _np(quats), _np(scales), vm, fx, fy, cx, cy, width, height,
                    near_plane, ortho, means2d, conics, depths, radii, rects)  # fmt: skip
            if pj is not None:
                pj.project_fwd(*args, _threads())
            else:
                _kernels().project_fwd(*args)
        ctx.pj = pj
        ctx.save_for_backward(means, quats, scales)
        ctx.vm = vm
        ctx.radii = radii
        ctx.cam = (fx, fy, cx, cy, width, height, ortho)
        out_dtype = means.dtype
        r = torch.from_numpy(radii)
        depths_t = torch.from_numpy(depths).to(out_dtype)
        rects_t = torch.from_numpy(rects)
        ctx.mark_non_differentiable(r, depths_t, rects_t)
        return (
            torch.from_numpy(means2d).to(out_dtype),
            torch.from_numpy(conics).to(out_dtype),
            depths_t,
            r,
            rects_t,
        )

    @staticmethod
    @once_differentiable
    def backward(
        ctx: FunctionCtx, g_means2d: torch.Tensor, g_conics: torch.Tensor, *_: torch.Tensor
    ) -> tuple[torch.Tensor | None, ...]:
        means, quats, scales = ctx.saved_tensors
        n = means.shape[0]
        g_means = np.zeros((n, 3), np.float32)
        g_quats = np.zeros((n, 4), np.float32)
        g_scales = np.zeros((n, 3), np.float32)
        fx, fy, cx, cy, width, height, ortho = ctx.cam
        if n:
            args = (_np(means), _np(quats), _np(scales), ctx.vm, fx, fy, cx, cy, width, height,
                    ortho, ctx.radii, _np(g_means2d), _np(g_conics), g_means, g_quats,
                    g_scales)  # fmt: skip
            if ctx.pj is not None:
                ctx.pj.project_bwd(*args, _threads())
            else:
                _kernels().project_bwd(*args)
        dt = means.dtype
        return (
            torch.from_numpy(g_means).to(dt),
            torch.from_numpy(g_quats).to(quats.dtype),
            torch.from_numpy(g_scales).to(scales.dtype),
            None, None, None, None, None, None,
        )  # fmt: skip


class _Rasterize(torch.autograd.Function):
    @staticmethod
    def forward(ctx: FunctionCtx, means2d: torch.Tensor, conics: torch.Tensor,
                opacities: torch.Tensor, colors: torch.Tensor, bins: _Bins, width: int,
                height: int) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
        """means2d [N, 2], conics [N, 3], opacities [N], colors [N, D] and the tile binning
        -> image [H, W, D], alpha [H, W, 1]."""
        kn = _kernels()
        dch = colors.shape[1]
        offsets, ids, simd = bins.offsets, bins.ids, bins.simd
        # Every pixel is written (the compiled kernels' tiles, numba's pixel loop).
        out_color = np.empty((height, width, dch), np.float32)
        final_t = np.empty((height, width), np.float32)
        last = np.empty((height, width), np.int32)
        m2, cn, op, col = _np(means2d), _np(conics), _np(opacities), _np(colors)
        # Per pair, the rows (numba) or half-rows (compiled) it composited a pixel in.
        row_used = np.zeros(ids.shape[0], np.uint16 if simd is None else np.uint32)
        if not ids.shape[0]:
            out_color.fill(0.0)
            final_t.fill(1.0)
            last.fill(0)
        else:
            if simd is not None:
                simd.raster_fwd(bins.prep, col, offsets, ids, bins.masks, width, height, dch,
                                out_color, final_t, last, row_used, _threads(), _isa())  # fmt: skip
            else:
                kn.raster_fwd(m2, cn, op, col, offsets, ids, width, height, out_color, final_t,
                              last, row_used)  # fmt: skip
        ctx.simd, ctx.isa = simd, _isa()
        ctx.arrays = (m2, cn, op, col, offsets, ids, final_t, last, row_used)
        ctx.prep = bins.prep
        ctx.size = (width, height)
        ctx.dtypes = (means2d.dtype, conics.dtype, opacities.dtype, colors.dtype)
        alpha = torch.from_numpy(1.0 - final_t).unsqueeze(-1)
        return torch.from_numpy(out_color).to(colors.dtype), alpha.to(colors.dtype)

    @staticmethod
    @once_differentiable
    def backward(
        ctx: FunctionCtx, g_color: torch.Tensor, g_alpha: torch.Tensor
    ) -> tuple[torch.Tensor | None, ...]:
        m2, cn, op, col, offsets, ids, final_t, last, row_used = ctx.arrays
        width, height = ctx.size
        n, dch = col.shape
        # Per Gaussian: d mean2d (2), d conic (3), d opacity, d colour (D); reduce_pairs
        # writes them whole.
        grads = (np.empty((n, 2), np.float32), np.empty((n, 3), np.float32),
                 np.empty(n, np.float32), np.empty((n, dch), np.float32))  # fmt: skip
        if not ids.shape[0]:
            for g in grads:
                g.fill(0.0)
        else:
            g_a = _np(g_alpha.reshape(height, width))  # a view where [H, W, 1] is contiguous
            g_isect = np.empty((ids.shape[0], 6 + dch), np.float32)
            if ctx.simd is not None:
                ctx.simd.raster_bwd(
                    ctx.prep, col, offsets, ids, width, height, dch, final_t, last, row_used,
                    _np(g_color), g_a, g_isect, _threads(), ctx.isa,
                )  # fmt: skip
                ctx.simd.reduce_pairs(ids, g_isect, grads)
            else:
                kn = _kernels()
                kn.raster_bwd(
                    m2, cn, op, col, offsets, ids, width, height, final_t, last, row_used,
                    _np(g_color), g_a, g_isect,
                )  # fmt: skip
                g_all = np.zeros((n, 6 + dch), np.float32)
                kn.reduce_isect(ids, g_isect, g_all)
                g_t = torch.from_numpy(g_all)  # torch's column copies beat numpy's
                return (*(g.to(d).contiguous() for g, d in zip(
                    (g_t[:, 0:2], g_t[:, 2:5], g_t[:, 5], g_t[:, 6:]), ctx.dtypes, strict=True)),
                    None, None, None)  # fmt: skip
        return (*(torch.from_numpy(g).to(d) for g, d in zip(grads, ctx.dtypes, strict=True)),
                None, None, None)  # fmt: skip


@dataclass(frozen=True)
class _Bins:
    """The tile binning: tile t owns ids[offsets[t]:offsets[t + 1]] (depth order). ``simd``:
    the compiled kernels that composite it (None: numba), with per pair the half-rows its
    ellipse reaches (``masks``; bin_pairs drops the pairs that reach none) and the Gaussians
    as its kernels take them (``prep``); ``rect_pairs``: the pairs of the Gaussians' tile
    rectangles (``n_isect``, as every backend counts it)."""

    offsets: np.ndarray
    ids: np.ndarray
    masks: np.ndarray | None
    prep: bytearray | None
    simd: ModuleType | None
    rect_pairs: int


def _bin(means2d: torch.Tensor, conics: torch.Tensor, opacities: torch.Tensor,
         depths: torch.Tensor, radii: torch.Tensor, rects: torch.Tensor, channels: int,
         width: int, height: int) -> _Bins:  # fmt: skip
    tiles_x, tiles_y = (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
    n_tiles = tiles_x * tiles_y
    # The backward must replay with the kernels that composited (same row decisions).
    simd = _compositing()
    if simd is not None and channels > simd.constants()["MAX_CHANNELS"]:
        simd = None
    pj = _projection()
    if not means2d.shape[0]:
        return _Bins(np.zeros(n_tiles + 1, np.int64), np.zeros(0, np.int32),
                     np.zeros(0, np.uint32), None, simd, 0)  # fmt: skip
    offsets = np.empty(n_tiles + 1, np.int64)
    if simd is not None:
        ids, masks, prep, rect_pairs = simd.bin_pairs(
            _np(means2d), _np(conics), _np(opacities), rects.numpy(), _np(depths),
            radii.numpy(), width, height, offsets, _threads())  # fmt: skip
        return _Bins(offsets, np.frombuffer(ids, np.int32), np.frombuffer(masks, np.uint32),
                     prep, simd, rect_pairs)  # fmt: skip
    if pj is not None:
        ids = np.frombuffer(pj.bin_tiles(rects.numpy(), _np(depths), radii.numpy(), tiles_x,
                                         tiles_y, offsets), np.int32)  # fmt: skip
    else:
        offsets, ids = _kernels().bin_tiles(rects.numpy(), _np(depths), radii.numpy(), n_tiles,
                                            tiles_x)  # fmt: skip
    return _Bins(offsets, ids, None, None, None, int(ids.shape[0]))


def rasterize_cpu(x: RasterInputs) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
    width, height = x.width, x.height
    means2d, conics, depths, radii, rects = _Project.apply(
        x.means, x.quats, x.scales, x.viewmat, x.K, width, height, x.near_plane, x.ortho
    )
    bins = _bin(means2d, conics, x.opacities, depths, radii, rects, x.colors.shape[1], width,
                height)  # fmt: skip
    color, alpha = _Rasterize.apply(means2d, conics, x.opacities, x.colors, bins, width, height)
    return color, alpha, tile_info(means2d, conics, depths, radii, rects, bins.rect_pairs)
