"""The compiled compositing kernels (worker/splat/_composite.cpp, AVX2 and AVX-512) against the
numba kernels they replace: the same image, transmittance, last contributor, used rows and
per-Gaussian gradients, on scenes that end pixels early, cut partial edge tiles and carry 1 to 5
channels; their binning (bin_pairs) against numba's, dropping only pairs that composite nothing;
AVX-512's forward against AVX2's to the bit, and either backward replaying the other's forward;
their input checks; and the backend's fallback to numba where they cannot run."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from tests.splat.conftest import random_scene
from worker.splat import _cpu, constants, rasterize


@pytest.fixture(scope="module")
def compiled():
    mod = _cpu.compiled_compositing()
    if mod is None:
        # CI builds the extension with `make install`: missing there is a failure, not a skip.
        if os.environ.get("CI"):
            pytest.fail(f"compiled compositing kernels unavailable: {_cpu.compiled_unavailable()}")
        pytest.skip(f"compiled compositing kernels unavailable: {_cpu.compiled_unavailable()}")
    return mod


@dataclass
class Binned:
    """A scene projected and binned by the numba kernels, with what bin_pairs needs."""

    m2: np.ndarray
    cn: np.ndarray
    op: np.ndarray
    col: np.ndarray
    offsets: np.ndarray
    ids: np.ndarray
    g_color: np.ndarray
    g_alpha: np.ndarray
    rects: np.ndarray
    depths: np.ndarray
    radii: np.ndarray


def _binned(params, width, height, model, seed=0):
    """Projection and tile binning by the numba kernels, as rasterize_cpu does them."""
    kn = _cpu._kernels()
    means, quats, scales, opacities, colors = (_cpu._np(p) for p in params)
    n = means.shape[0]
    f = float(width) if model == "pinhole" else width / 2.4
    vm = np.eye(4, dtype=np.float32)
    m2, cn = np.zeros((n, 2), np.float32), np.zeros((n, 3), np.float32)
    dep, rad, rects = np.zeros(n, np.float32), np.zeros(n, np.int32), np.zeros((n, 4), np.int32)
    kn.project_fwd(means, quats, scales, vm, f, f, width / 2, height / 2, width, height, 0.01,
                   model == "ortho", m2, cn, dep, rad, rects)  # fmt: skip
    tx, ty = (width + 15) // 16, (height + 15) // 16
    offsets, ids = kn.bin_tiles(rects, dep, rad, tx * ty, tx)
    rng = np.random.default_rng(seed)
    g_color = rng.standard_normal((height, width, colors.shape[1])).astype(np.float32)
    g_alpha = rng.standard_normal((height, width)).astype(np.float32)
    return Binned(m2, cn, opacities, colors, offsets, ids, g_color, g_alpha, rects, dep, rad)


def _bin_pairs(compiled, b, width, height, threads=2):
    """bin_pairs on b's projection: offsets, ids, masks, prep, rect_pairs."""
    tiles = ((width + 15) // 16) * ((height + 15) // 16)
    offsets = np.empty(tiles + 1, np.int64)
    ids, masks, prep, rect_pairs = compiled.bin_pairs(b.m2, b.cn, b.op, b.rects, b.depths,
                                                      b.radii, width, height, offsets,
                                                      threads)  # fmt: skip
    return offsets, np.frombuffer(ids, np.int32), np.frombuffer(masks, np.uint32), prep, rect_pairs


def _tile_of(offsets):
    return np.repeat(np.arange(offsets.shape[0] - 1), np.diff(offsets))


def _on_numba_pairs(b, offsets, ids, values):
    """Per-pair values of a compiled binning placed on numba's pairs (0 where it has none),
    checking that its pairs are numba's in numba's order."""
    n = b.m2.shape[0]
    key_n = _tile_of(b.offsets) * n + b.ids
    key_c = _tile_of(offsets) * n + ids
    order = np.argsort(key_n, kind="stable")
    pos = order[np.minimum(np.searchsorted(key_n[order], key_c), key_n.shape[0] - 1)]
    assert np.array_equal(key_n[pos], key_c), "a compiled pair numba does not list"
    assert (np.diff(pos) > 0).all(), "compiled pairs out of numba's order"
    out = np.zeros(key_n.shape[0], values.dtype)
    out[pos] = values
    return out


def _last_ids(last, offsets, ids, width, height):
    """A pixel's last composited Gaussian (-1: none) from its in-tile last index."""
    tx = (width + 15) // 16
    ys, xs = np.mgrid[0:height, 0:width]
    start = offsets[:-1][(ys // 16) * tx + xs // 16]
    return np.where(last > 0, ids[np.maximum(start + last - 1, 0)], -1)


def _isa(compiled, isa):
    if isa not in compiled.isas():
        pytest.skip(f"this CPU cannot run {isa} (it runs {compiled.isas()})")
    return isa


def _run(impl, compiled, b, width, height, threads=2, isa="best", bwd_isa=None):
    """Forward and backward by numba on its binning, or compiled on bin_pairs': image, T, last
    contributor, used rows on numba's pairs, per-Gaussian gradients ("raw": the compiled
    kernels' own outputs on their own pairs)."""
    dch = b.col.shape[1]
    offsets, ids = b.offsets, b.ids
    if impl != "numba":
        offsets, ids, masks, prep, _ = _bin_pairs(compiled, b, width, height, threads)
    color = np.zeros((height, width, dch), np.float32)
    final_t = np.ones((height, width), np.float32)
    last = np.zeros((height, width), np.int32)
    row_used = np.zeros(ids.shape[0], np.uint16 if impl == "numba" else np.uint32)
    g_isect = np.empty((ids.shape[0], 6 + dch), np.float32)
    kn = _cpu._kernels()
    if impl == "numba":
        kn.raster_fwd(b.m2, b.cn, b.op, b.col, offsets, ids, width, height, color, final_t,
                      last, row_used)  # fmt: skip
        kn.raster_bwd(b.m2, b.cn, b.op, b.col, offsets, ids, width, height, final_t, last,
                      row_used, b.g_color, b.g_alpha, g_isect)  # fmt: skip
    else:
        compiled.raster_fwd(prep, b.col, offsets, ids, masks, width, height, dch, color,
                            final_t, last, row_used, threads, isa)  # fmt: skip
        compiled.raster_bwd(prep, b.col, offsets, ids, width, height, dch, final_t, last,
                            row_used, b.g_color, b.g_alpha, g_isect, threads,
                            bwd_isa or isa)  # fmt: skip
    if impl == "raw":
        return color, final_t, last, row_used, g_isect
    g_all = np.zeros((b.m2.shape[0], 6 + dch), np.float32)
    kn.reduce_isect(ids, g_isect, g_all)
    rows = _rows(row_used) if impl == "numba" else _on_numba_pairs(b, offsets, ids, _rows(row_used))
    return color, final_t, _last_ids(last, offsets, ids, width, height), rows, g_all


def _rows(used):
    """The compiled forward's half-row bits (2 r + h) as numba's row bits (r)."""
    if used.dtype == np.uint16:
        return used
    rows = np.zeros(used.shape, np.uint16)
    for r in range(16):
        rows |= ((((used >> (2 * r)) | (used >> (2 * r + 1))) & 1) << r).astype(np.uint16)
    return rows


def _scene(kind, n, channels, seed):
    means, quats, scales, opacities, colors = random_scene(n, seed)
    if kind == "opaque":  # dense near-opaque layers: most pixels end early
        scales = scales * 3.0
        opacities = torch.rand(n, generator=torch.Generator().manual_seed(seed)) * 0.09 + 0.9
    elif kind == "stacked":  # all on the axis: every centre pixel sees every Gaussian
        means = torch.zeros(n, 3)
        means[:, 2] = torch.linspace(3.0, 6.0, n)
        scales = torch.full((n, 3), 0.3)
        opacities = torch.full((n,), 0.02)
    colors = torch.rand(n, channels, generator=torch.Generator().manual_seed(seed + 1))
    return [means, quats, scales, opacities, colors]


@pytest.mark.parametrize("model", ["pinhole", "ortho"])
@pytest.mark.parametrize(
    ("kind", "n", "channels", "size"),
    [("translucent", 600, 3, (70, 50)), ("opaque", 800, 3, (96, 80)),
     ("translucent", 400, 1, (33, 47)), ("translucent", 400, 5, (64, 64)),
     ("stacked", 300, 3, (48, 48))],
    ids=["rgb-partial-tiles", "opaque-early-stop", "gray-odd-size", "5-channel", "stacked"],
)  # fmt: skip
@pytest.mark.parametrize("isa", ["avx2", "avx512"])
def test_compiled_kernels_match_numba(compiled, isa, model, kind, n, channels, size):
    width, height = size
    b = _binned(_scene(kind, n, channels, seed=n + channels), width, height, model)
    assert b.ids.shape[0] > 0
    want = _run("numba", compiled, b, width, height)
    got = _run("compiled", compiled, b, width, height, isa=_isa(compiled, isa))
    np.testing.assert_allclose(got[0], want[0], atol=2e-5, rtol=1e-4)
    np.testing.assert_allclose(got[1], want[1], atol=2e-5, rtol=1e-4)
    # last contributor and used rows are decisions: a T within rounding of T_EPS may flip one
    # pixel.
    assert (got[2] == want[2]).mean() > 0.999
    assert (got[3] == want[3]).mean() > 0.999
    if kind == "opaque":
        assert (want[1] < 0.01).mean() > 0.3  # early termination was exercised
    scale = np.abs(want[4]).max(axis=0) + 1e-12
    rel = np.abs(got[4] - want[4]).max(axis=0) / scale
    assert rel.max() < 2e-3, rel
    assert np.abs(want[4]).max() > 0


@pytest.mark.parametrize("isa", ["avx2", "avx512"])
def test_thread_count_does_not_change_the_result(compiled, isa):
    b = _binned(_scene("translucent", 2000, 3, seed=7), 128, 96, "pinhole")
    one = _run("compiled", compiled, b, 128, 96, threads=1, isa=_isa(compiled, isa))
    two = _run("compiled", compiled, b, 128, 96, threads=2, isa=isa)
    for a, c in zip(one, two, strict=True):
        np.testing.assert_array_equal(a, c)


@pytest.mark.parametrize("model", ["pinhole", "ortho"])
@pytest.mark.parametrize(("kind", "n", "channels", "size"),
                         [("translucent", 3000, 3, (150, 70)), ("opaque", 1500, 3, (96, 80)),
                          ("translucent", 800, 5, (40, 72)), ("stacked", 300, 1, (48, 48))],
                         ids=["rgb", "opaque", "5-channel", "stacked-gray"])  # fmt: skip
def test_avx512_forward_is_avx2_to_the_bit_and_either_backward_replays_either(
        compiled, model, kind, n, channels, size):
    """Same image, T, last index and used half-rows to the bit (the same per-lane arithmetic:
    the backward of either may run on the forward of the other); per-pair gradients to
    rounding (sums in another order, a more exact 1 / (1 - alpha) estimate)."""
    _isa(compiled, "avx512")
    width, height = size
    b = _binned(_scene(kind, n, channels, seed=3 * n + channels), width, height, model)
    two = _run("raw", compiled, b, width, height, isa="avx2")
    wide = _run("raw", compiled, b, width, height, isa="avx512")
    for a, c in zip(two[:4], wide[:4], strict=True):
        np.testing.assert_array_equal(a, c)
    assert two[3].any() and (two[1] < 1.0).any()
    crossed = _run("raw", compiled, b, width, height, isa="avx2", bwd_isa="avx512")
    scale = np.abs(two[4]).max(axis=0) + 1e-12
    for got in (wide[4], crossed[4]):
        assert (np.abs(got - two[4]).max(axis=0) / scale).max() < 1e-4
    np.testing.assert_array_equal(crossed[4], wide[4])  # the backward decides alone


def test_instruction_sets_are_named_and_checked(compiled):
    assert compiled.isas()[0] == "avx2"
    b = _binned(_scene("translucent", 300, 3, seed=4), 40, 40, "pinhole")
    with pytest.raises(ValueError, match="isa must be best, avx2 or avx512"):
        _run("compiled", compiled, b, 40, 40, isa="sse4")
    if "avx512" not in compiled.isas():
        with pytest.raises(RuntimeError, match="AVX-512"):
            _run("compiled", compiled, b, 40, 40, isa="avx512")
    best = _run("compiled", compiled, b, 40, 40)
    widest = _run("compiled", compiled, b, 40, 40, isa=compiled.isas()[-1])
    for a, c in zip(best, widest, strict=True):
        np.testing.assert_array_equal(a, c)


def test_compiled_constants_are_the_rasterizer_constants(compiled):
    c = compiled.constants()
    assert c["TILE"] == constants.TILE
    assert c["ALPHA_MAX"] == pytest.approx(constants.ALPHA_MAX, rel=1e-7)
    assert c["ALPHA_MIN"] == pytest.approx(constants.ALPHA_MIN, rel=1e-12)
    assert c["T_EPS"] == pytest.approx(constants.T_EPS, rel=1e-7)


def test_bin_pairs_drops_only_pairs_that_composite_nothing(compiled):
    """bin_pairs lists numba's pairs in numba's order less those whose ellipse reaches no pixel
    centre, which composite nothing in numba's forward; each kept pair's mask holds every
    half-row the forward composited it in; rect_pairs counts the tile rectangles' pairs."""
    dropped = 0
    for model, kind, size in (("pinhole", "translucent", (70, 50)), ("ortho", "opaque", (96, 80)),
                              ("pinhole", "stacked", (48, 48))):  # fmt: skip
        width, height = size
        b = _binned(_scene(kind, 500, 3, seed=11), width, height, model)
        offsets, ids, masks, _, rect_pairs = _bin_pairs(compiled, b, width, height)
        assert rect_pairs == b.ids.shape[0]
        kept = _on_numba_pairs(b, offsets, ids, np.ones(ids.shape[0], np.uint8)).astype(bool)
        numba_rows = _run("numba", compiled, b, width, height)[3]
        assert not numba_rows[~kept].any()
        dropped += int((~kept).sum())
        used = _run("raw", compiled, b, width, height)[3]
        assert not (used & ~masks).any()
        one = _bin_pairs(compiled, b, width, height, threads=1)
        for a, c in zip(one[:3], (offsets, ids, masks), strict=True):
            np.testing.assert_array_equal(a, c)
        assert bytes(one[3]) == bytes(_bin_pairs(compiled, b, width, height)[3])
    assert dropped > 0


def test_bin_pairs_fills_in_depth_bands_as_one_thread(compiled):
    """From 4096 Gaussians the fill runs a depth band a thread: any thread count must list
    numba's pairs in numba's order, ties in depth (here most Gaussians share one of five
    depths, so band cuts fall on ties) included."""
    width, height = 96, 80
    means, quats, scales, opacities, colors = _scene("translucent", 6000, 3, seed=21)
    means[:, 2] = 3.0 + torch.randint(0, 5, (6000,), generator=torch.Generator().manual_seed(2))
    b = _binned([means, quats, scales, opacities, colors], width, height, "ortho")
    assert (b.radii > 0).sum() > 4096
    one = _bin_pairs(compiled, b, width, height, threads=1)
    _on_numba_pairs(b, one[0], one[1], np.ones(one[1].shape[0], np.uint8))
    for threads in (2, 3, 5):
        other = _bin_pairs(compiled, b, width, height, threads=threads)
        for a, c in zip(one[:3], other[:3], strict=True):
            np.testing.assert_array_equal(a, c)


@pytest.mark.parametrize("isa", ["avx2", "avx512"])
def test_alpha_is_the_exact_weight_to_float_rounding(compiled, isa):
    """The kernels' exponential (a degree-4 polynomial after range reduction): one white
    Gaussian over an empty tile grid composites its alpha as the colour (T before it is 1), so
    every pixel it reaches must hold min(0.99, op exp(-sigma)) of float64 within a few ulp."""
    width, height = 64, 48
    m2 = np.array([[30.3, 21.7]], np.float32)
    cn = np.array([[0.011, 0.004, 0.019]], np.float32)  # a wide, tilted ellipse
    rects = np.array([[0, 0, 4, 3]], np.int32)
    for opacity in (0.995, 0.6, 0.05):
        op = np.array([opacity], np.float32)
        offsets = np.empty(13, np.int64)
        ids, masks, prep, _ = compiled.bin_pairs(m2, cn, op, rects, np.ones(1, np.float32),
                                                 np.array([40], np.int32), width, height,
                                                 offsets, 1)  # fmt: skip
        ids, masks = np.frombuffer(ids, np.int32), np.frombuffer(masks, np.uint32)
        color = np.empty((height, width, 1), np.float32)
        final_t, last = np.empty((height, width), np.float32), np.empty((height, width), np.int32)
        compiled.raster_fwd(prep, np.ones((1, 1), np.float32), offsets, ids, masks, width,
                            height, 1, color, final_t, last, np.zeros(ids.shape[0], np.uint32),
                            1, _isa(compiled, isa))  # fmt: skip
        ys, xs = np.mgrid[0:height, 0:width] + 0.5
        dx, dy = m2[0, 0] - xs.astype(np.float64), m2[0, 1] - ys.astype(np.float64)
        a, b, c = cn[0].astype(np.float64)
        want = np.minimum(0.99, float(op[0]) * np.exp(-(0.5 * (a * dx * dx + c * dy * dy)
                                                       + b * dx * dy)))  # fmt: skip
        live = want >= 1.0 / 255.0 * (1 + 1e-5)  # off the threshold, where rounding decides
        assert live.sum() > 500 and (want[live] < 0.99).any()
        rel = np.abs(color[..., 0][live] - want[live]) / want[live]
        # ~8e-7 here, the float32 arithmetic of sigma at pixel offsets up to ~30 included (a
        # polynomial one degree shorter gives 3e-6)
        assert rel.max() < 1.5e-6, rel.max()
        assert (color[..., 0][want < 1.0 / 255.0 * (1 - 1e-5)] == 0).all()


def test_reduce_pairs_sums_as_numba_to_the_bit(compiled):
    """reduce_pairs writes its outputs whole (stale values and Gaussians without pairs give
    way to the sums, 0 for the latter): numba's reduce_isect into zeros, to the bit."""
    rng = np.random.default_rng(5)
    ids = rng.integers(0, 250, 5000).astype(np.int32)  # Gaussians 250..299 have no pair
    for width in (8, 9, 11):
        g_isect = rng.standard_normal((ids.shape[0], width)).astype(np.float32)
        want = np.zeros((300, width), np.float32)
        _cpu._kernels().reduce_isect(ids, g_isect, want)
        got = np.full((300, width), np.nan, np.float32)
        compiled.reduce_pairs(ids, g_isect, [got])
        np.testing.assert_array_equal(got, want)
        # Split as the backward returns them: mean2d, conic, opacity (1-D), colour.
        parts = [np.full((300, 2), 7.0, np.float32), np.full((300, 3), np.nan, np.float32),
                 np.full(300, -1.0, np.float32), np.full((300, width - 6), 3.0, np.float32)]
        compiled.reduce_pairs(ids, g_isect, parts)
        np.testing.assert_array_equal(np.column_stack(parts), want)
    with pytest.raises(ValueError, match="ids"):
        compiled.reduce_pairs(ids, g_isect, [np.zeros((200, width), np.float32)])
    with pytest.raises(ValueError, match="one row per id"):
        compiled.reduce_pairs(ids[:-1], g_isect, [got])
    with pytest.raises(ValueError, match="columns"):
        compiled.reduce_pairs(ids, g_isect, [np.zeros((300, width - 1), np.float32)])
    with pytest.raises(ValueError, match="N rows"):
        compiled.reduce_pairs(ids, g_isect, [np.zeros((300, 5), np.float32),
                                             np.zeros((299, width - 5), np.float32)])
    with pytest.raises(TypeError, match="outs"):
        compiled.reduce_pairs(ids, g_isect, [np.zeros((300, width), np.float64)])
    with pytest.raises(ValueError, match="outs"):
        compiled.reduce_pairs(ids, g_isect, [])


def test_bad_arrays_are_refused_with_a_reason(compiled):
    width = height = 32
    b = _binned(_scene("translucent", 200, 3, seed=3), width, height, "pinhole")
    offsets, ids, masks, prep, _ = _bin_pairs(compiled, b, width, height)
    col = b.col
    color = np.zeros((height, width, 3), np.float32)
    final_t = np.ones((height, width), np.float32)
    last = np.zeros((height, width), np.int32)
    half_used = np.zeros(ids.shape[0], np.uint32)

    def fwd(**over):
        a = dict(prep=prep, col=col, offsets=offsets, ids=ids, masks=masks, dch=3, color=color,
                 used=half_used)  # fmt: skip
        a.update(over)
        compiled.raster_fwd(a["prep"], a["col"], a["offsets"], a["ids"], a["masks"], width,
                            height, a["dch"], a["color"], final_t, last, a["used"], 1)  # fmt: skip

    with pytest.raises(TypeError, match="colors"):
        fwd(col=col.astype(np.float64))
    with pytest.raises(ValueError, match="colors"):
        fwd(col=col[:-1])
    with pytest.raises(ValueError, match="prep"):
        fwd(prep=prep[:-1])
    with pytest.raises(ValueError, match="offsets"):
        bad = offsets.copy()
        bad[-1] += 1
        fwd(offsets=bad)
    with pytest.raises(ValueError, match="ids"):
        bad = ids.copy()
        bad[0] = b.m2.shape[0]
        fwd(ids=bad)
    with pytest.raises(ValueError, match="masks"):
        fwd(masks=masks[:-1])
    with pytest.raises(ValueError, match="channels"):
        fwd(dch=65)
    with pytest.raises(TypeError, match="half_used"):  # numba's 16-bit row masks
        fwd(used=np.zeros(ids.shape[0], np.uint16))
    with pytest.raises(TypeError, match="out_color"):
        ro = color.copy()
        ro.flags.writeable = False
        fwd(color=ro)
    fwd()
    bad_last = last.copy()
    bad_last[0, 0] = ids.shape[0] + 1
    g_isect = np.empty((ids.shape[0], 9), np.float32)
    with pytest.raises(ValueError, match="last"):
        compiled.raster_bwd(prep, col, offsets, ids, width, height, 3, final_t, bad_last,
                            half_used, b.g_color, b.g_alpha, g_isect, 1)  # fmt: skip
    bad_rects = b.rects.copy()
    bad_rects[np.argmax(b.radii > 0), 2] = 99
    with pytest.raises(ValueError, match="rects"):
        compiled.bin_pairs(b.m2, b.cn, b.op, bad_rects, b.depths, b.radii, width, height,
                           np.empty(offsets.shape[0], np.int64), 1)  # fmt: skip
    with pytest.raises(ValueError, match="offsets"):
        compiled.bin_pairs(b.m2, b.cn, b.op, b.rects, b.depths, b.radii, width, height,
                           np.empty(3, np.int64), 1)  # fmt: skip


def test_backend_falls_back_to_numba_where_the_kernels_cannot_run(monkeypatch, camera):
    params = list(random_scene(300, 5))
    args = (camera["viewmat"], camera["K_pinhole"], camera["width"], camera["height"])
    want, _, _ = rasterize(*params, *args, backend="cpu")
    monkeypatch.setattr(_cpu, "_compiled", None)
    monkeypatch.setattr(_cpu, "_compiled_error", "this CPU lacks AVX2 or FMA")
    monkeypatch.setattr(_cpu, "COMPOSITING", "compiled")
    with pytest.raises(RuntimeError, match="AVX2"):
        rasterize(*params, *args, backend="cpu")
    monkeypatch.setattr(_cpu, "COMPOSITING", "auto")
    got, _, _ = rasterize(*params, *args, backend="cpu")
    torch.testing.assert_close(got, want, atol=2e-5, rtol=1e-4)
