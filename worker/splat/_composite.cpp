// Compositing kernels of the CPU rasterizer with explicit AVX2, and AVX-512 where the CPU has it
// (picked per call: isa "best"): the forward and backward of worker/splat/_kernels.py
// (raster_fwd, raster_bwd), same outputs and conventions but one: the forward records per pair
// the half-rows it composited (numba's kernels: the rows), and the backward runs exactly those;
// the numba kernels stay the fallback (no AVX2/FMA, no compiler at install time). The AVX-512
// kernels are the AVX2 ones with a tile row per vector (see there). Their input is bin_pairs':
// the tile binning with, per pair, the half-rows its ellipse reaches, and the Gaussians
// prepared once for all three (``Prep``).
//
// Why code of our own: at 256 px / 20k Gaussians 63 % (pinhole) and 52 % (ortho) of the 16-lane
// row loops in the numba kernels composite nothing, and numba's vectoriser could not be made to
// run shorter rows (bench/README.md, "Rasterizer"). Here a (tile, Gaussian) pair runs only the
// 8-lane halves of the tile rows its ellipse reaches: the binning tests all 16 rows at once in
// two vectors into a 32-bit mask (the square roots once per tile row of a Gaussian), drops the
// pairs that reach nothing, and the kernels walk the mask's bits. Everything a pair's rows need
// (logs, 1 / A) is worked out once per Gaussian, not once per tile; the backward keeps a pair's
// gradient in registers over its half-rows and sums it once. Measured against the numba
// kernels by bench/raster.py (bench/README.md).
//
// Lanes outside a row's ellipse interval have alpha < ALPHA_MIN (the interval has margins), so
// skipping them gives what the full row gives. Arrays come through the buffer protocol (no
// numpy headers at build time); the GIL is released while the kernels run; tiles are shared out
// dynamically over n_threads std::threads.

#include "_pybuffer.h"  // worker/ (setup.py include_dirs)
#include "splat/_binning.h"
#include "splat/_parallel.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <exception>
#include <memory>
#include <string>
#include <vector>

namespace {

constexpr int TILE = 16;
constexpr int NPIX = TILE * TILE;
// Must equal worker/splat/constants.py (checked from Python: constants()).
constexpr float ALPHA_MAX = 0.99f;
constexpr double ALPHA_MIN = 1.0 / 255.0;
constexpr double LOG2_ALPHA_MIN = -7.994353436858858;  // log2(1 / 255)
constexpr double LN2 = 0.6931471805599453;
constexpr float T_EPS = 1e-4f;
// 2^x = 1 + x q(x) on |x| <= 1/2, q(x) = sum EXP2_Q[i] x^i: minimax in relative error.
constexpr float EXP2_Q[5] = {0.6931469776f, 0.24022242082f, 0.055507337456f, 0.0096715128622f,
                             0.001326472708f};
constexpr int MAX_CHANNELS = 64;  // more colour channels: the numba kernels

// One Gaussian on screen with what its row intervals need (``reach``).
struct Prep {
    float mx, my, ca, cb, cc, op;
    float smax_r, ia, k;  // row interval: sigma <= smax_r, 1 / A, (C - B^2 / A) / 2
    float lop;            // log2(op)
    int ok;               // op >= ALPHA_MIN
};

void prepare(const float* m2, const float* cn, const float* opa, int64_t lo, int64_t hi,
             Prep* out) {
    for (int64_t g = lo; g < hi; ++g) {
        Prep& p = out[g];
        p.mx = m2[2 * g];
        p.my = m2[2 * g + 1];
        p.ca = cn[3 * g];
        p.cb = cn[3 * g + 1];
        p.cc = cn[3 * g + 2];
        p.op = opa[g];
        p.ok = p.op >= ALPHA_MIN;
        if (!p.ok) {  // never composited; zeros rather than stale bytes in bin_pairs' output
            p.smax_r = p.ia = p.k = p.lop = 0.0f;
            continue;
        }
        // One logarithm, not two: log(op / ALPHA_MIN) from log2(op), equal to double rounding
        // (it only places the reach test's margin).
        const double lop = std::log2(static_cast<double>(p.op));
        p.smax_r = static_cast<float>((lop - LOG2_ALPHA_MIN) * LN2) + 0.05f;
        p.ia = 1.0f / p.ca;
        p.k = 0.5f * (p.cc - p.cb * p.cb * p.ia);
        p.lop = static_cast<float>(lop);
    }
}

using splat::parallel_for;
using splat::parallel_for_workers;

// An array kept between calls, uninitialised: the rasterizer runs at the same sizes step after
// step, and fresh arrays of these sizes cost page faults (or zeroing) on every call, ~0.4 ms of
// the binning at 256 px / 20k Gaussians. Each is per calling thread (thread_local) and grows to
// the largest call's size.
template <typename T>
struct Scratch {
    std::unique_ptr<T[]> data;
    size_t size = 0;
    T* get(size_t n) {
        if (n > size) {
            data.reset(new T[n]);
            size = n;
        }
        return data.get();
    }
};

void prepare_all(const float* m2, const float* cn, const float* opa, int64_t n, int n_threads,
                 Prep* prep) {
    constexpr int64_t CHUNK = 4096;
    const int chunks = static_cast<int>((n + CHUNK - 1) / CHUNK);
    parallel_for(chunks, n_threads, [&](int c) {
        prepare(m2, cn, opa, c * CHUNK, std::min(n, (c + 1) * CHUNK), prep);
    });
}

struct FwdArgs {
    const Prep* prep;
    const float* colors;
    const int64_t* offsets;
    const int32_t* ids;
    const uint32_t* masks;  // per pair: the half-rows its ellipse reaches (bin_pairs)
    int n_tiles, width, height, dch;
    float* out_color;
    float* out_t;
    int32_t* out_last;
    uint32_t* half_used;  // per pair: the half-rows where it composited a pixel
};

struct BinArgs {
    const Prep* prep;
    const int32_t* rects;
    const float* depths;
    const int32_t* radii;
    int64_t n;
    int tiles_x, tiles_y, width, height;
};

struct BwdArgs {
    const Prep* prep;
    const float* colors;
    const int64_t* offsets;
    const int32_t* ids;
    int n_tiles, width, height, dch;
    const float* final_t;
    const int32_t* last;
    const uint32_t* half_used;
    const float* g_color;
    const float* g_alpha;
    float* g_isect;
};

struct Binning {
    Scratch<int64_t> first;   // a Gaussian's first rectangle pair, [n + 1]
    Scratch<int32_t> count;   // its reaching pairs, listed from first[g]:
    Scratch<int32_t> tile_of;  // their tiles
    Scratch<uint32_t> mask_of;  // and half-row masks
    // The fill runs in depth bands, a thread a band: band b holds the Gaussians of depth in
    // [cuts[b - 1], cuts[b]), counted per band (and worker) with the pairs, so each band knows
    // where its pairs go in every tile before any is written.
    std::vector<float> cuts;
    int bands = 1;
    std::vector<int64_t> per_worker;  // pairs per worker, band and tile
    std::vector<int32_t> order;       // visible Gaussians by depth
};

// Depth cuts for ``bands`` bands of about as many visible Gaussians (quantiles of a sample; any
// cuts give the same binning, only the fill's balance depends on them).
void depth_cuts(const BinArgs& B, int bands, std::vector<float>& cuts) {
    cuts.clear();
    std::vector<float> sample;
    const int64_t stride = std::max<int64_t>(1, B.n / 1024);  // ~1k depths: quantiles to ~3 %
    for (int64_t g = 0; g < B.n; g += stride)
        if (B.radii[g] > 0) sample.push_back(B.depths[g]);
    if (sample.empty()) return;
    std::sort(sample.begin(), sample.end());
    for (int b = 1; b < bands; ++b)
        cuts.push_back(sample[sample.size() * static_cast<size_t>(b) / bands]);
}

inline int band_of(const std::vector<float>& cuts, float depth) {
    return static_cast<int>(std::upper_bound(cuts.begin(), cuts.end(), depth) - cuts.begin());
}

void bin_fill(const BinArgs& B, const int64_t* offsets, Binning& S, int32_t* ids,
              uint32_t* masks) {
    const int64_t n_tiles = int64_t{B.tiles_x} * B.tiles_y;
    const int bands = S.bands;
    const int workers = static_cast<int>(S.per_worker.size() / (bands * n_tiles));
    const int64_t* first = S.first.data.get();
    const int32_t* count = S.count.data.get();
    const int32_t* tile_of = S.tile_of.data.get();
    const uint32_t* mask_of = S.mask_of.data.get();
    // Band b's first slot in tile t: the tile's start and the pairs of the bands in front.
    std::vector<int64_t> cursor(bands * n_tiles);
    for (int64_t t = 0; t < n_tiles; ++t) {
        int64_t at = offsets[t];
        for (int b = 0; b < bands; ++b) {
            cursor[b * n_tiles + t] = at;
            for (int w = 0; w < workers; ++w) at += S.per_worker[(w * bands + b) * n_tiles + t];
        }
    }
    // The order's band boundaries (it is sorted by depth).
    std::vector<size_t> bound(bands + 1, S.order.size());
    bound[0] = 0;
    for (int b = 1; b < bands; ++b) {
        const float cut = S.cuts[b - 1];
        bound[b] = static_cast<size_t>(
            std::lower_bound(S.order.begin(), S.order.end(), cut,
                             [&](int32_t g, float c) { return B.depths[g] < c; }) -
            S.order.begin());
    }
    parallel_for(bands, bands, [&](int b) {
        int64_t* cur = cursor.data() + b * n_tiles;
        const size_t hi = bound[b + 1];
        for (size_t i = bound[b]; i < hi; ++i) {
            // Depth order visits the Gaussians' records at random: fetch them ahead (-8 % of
            // the binning, bench/README.md).
            if (i + 16 < hi) {
                __builtin_prefetch(first + S.order[i + 16]);
                __builtin_prefetch(count + S.order[i + 16]);
            }
            if (i + 8 < hi) {
                const int64_t f = first[S.order[i + 8]];
                __builtin_prefetch(tile_of + f);
                __builtin_prefetch(mask_of + f);
            }
            const int32_t g = S.order[i];
            for (int64_t j = first[g]; j < first[g] + count[g]; ++j) {
                const int64_t k = cur[tile_of[j]]++;
                ids[k] = g;
                masks[k] = mask_of[j];
            }
        }
    });
}
}  // namespace

#if defined(__x86_64__) || defined(_M_X64)
#include <immintrin.h>

#pragma GCC push_options
#pragma GCC target("avx2,fma")

namespace {

inline __m256 vset(float v) { return _mm256_set1_ps(v); }

// 2^y for y <= 0 reduced as _kernels._exp_neg reduces it (n = round(y), |x| <= 1/2), 2^x - 1
// as x q(x), q a degree-4 minimax fit of the relative error (< 2e-7, as numba's degree-6
// Cephes polynomial in float: tests/splat/test_composite.py), 2^n written into the exponent
// bits off the critical path: 12 operations, not 14 (bench/README.md, "A software pipeline, a
// record a half-row, a shorter exponential").
inline __m256 exp2_neg(__m256 y) {
    const __m256 n = _mm256_round_ps(y, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    const __m256 x = _mm256_sub_ps(y, n);
    const __m256 scale = _mm256_castsi256_ps(_mm256_slli_epi32(
        _mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23));
    const __m256 x2 = _mm256_mul_ps(x, x);
    const __m256 lo = _mm256_fmadd_ps(vset(EXP2_Q[1]), x, vset(EXP2_Q[0]));
    const __m256 hi = _mm256_fmadd_ps(vset(EXP2_Q[4]), x2,
                                      _mm256_fmadd_ps(vset(EXP2_Q[3]), x, vset(EXP2_Q[2])));
    return _mm256_fmadd_ps(_mm256_fmadd_ps(x2, hi, lo), _mm256_mul_ps(x, scale), scale);
}

// A pair's weight op * exp(-sigma) over its half-rows, worked in log2: the half's dx and its
// -log2(e) A dx^2 / 2 once per pair, so a half-row costs two operations before the
// exponential (was six with the scaling); the forward and the backward both use these, so
// they take the same decisions.
constexpr float LOG2E = 1.4426950408889634f;
// The per-half-row scalars (dy, -log2(e) B dy, -log2(e) C dy^2 / 2 + log2 op) are worked out for
// the 16 rows in vector operations, the scalar arithmetic lane by lane, and read back as
// broadcasts from memory (load ports, not a vector port per broadcast).
struct PairRows {
    __m256 dx[2], qx[2];  // per half h: mean - pixel centre, -log2(e) A dx^2 / 2
    __m256 lop, lo;       // log2(op): sigma = 0; log2(op) - 12 log2(e): the numba clamp
    alignas(32) float dy[TILE], by[TILE], cy[TILE];  // per row
};

inline PairRows pair_rows(const Prep& p, const __m256 pcx_h[2], int y0) {
    PairRows r;
    const __m256 nhla = vset(-0.5f * LOG2E * p.ca);
    for (int h = 0; h < 2; ++h) {
        r.dx[h] = _mm256_sub_ps(vset(p.mx), pcx_h[h]);
        r.qx[h] = _mm256_mul_ps(_mm256_mul_ps(nhla, r.dx[h]), r.dx[h]);
    }
    r.lop = vset(p.lop);
    r.lo = vset(p.lop - 12.0f * LOG2E);
    const __m256 rows = _mm256_setr_ps(0.5f, 1.5f, 2.5f, 3.5f, 4.5f, 5.5f, 6.5f, 7.5f);
    const __m256 nlb = vset(-LOG2E * p.cb), nhlc = vset(-0.5f * LOG2E * p.cc);
    for (int h = 0; h < 2; ++h) {  // rows 8 h .. 8 h + 7
        const __m256 dy = _mm256_sub_ps(
            vset(p.my), _mm256_add_ps(rows, vset(static_cast<float>(y0 + 8 * h))));
        _mm256_store_ps(r.dy + 8 * h, dy);
        _mm256_store_ps(r.by + 8 * h, _mm256_mul_ps(nlb, dy));
        _mm256_store_ps(r.cy + 8 * h, _mm256_fmadd_ps(_mm256_mul_ps(nhlc, dy), dy, r.lop));
    }
    return r;
}

// log2(op) - log2(e) sigma at half-row v; sigma >= 0 where it is <= log2(op).
inline __m256 log2_weight(const PairRows& r, unsigned v) {
    return _mm256_fmadd_ps(r.dx[v & 1], vset(r.by[v >> 1]),
                           _mm256_add_ps(r.qx[v & 1], vset(r.cy[v >> 1])));
}

// op * exp(-sigma) with sigma clamped to [0, 12], as numba's op * _exp_neg(max(sigma, 0)).
inline __m256 weight(const PairRows& r, __m256 y) {
    return exp2_neg(_mm256_max_ps(_mm256_min_ps(y, r.lop), r.lo));
}

// Walks the half-rows of mask m with the next one's evaluation (the exponential: a long
// dependent chain) issued before this one's update, so the out-of-order core always has
// independent work beside the update's chain through the tile state (bench/README.md, "A
// software pipeline, a record a half-row, a shorter exponential": 5-9 % faster than two
// evaluations then two updates). Updates run in bit order, as one at a time would run them:
// the forward's pixels and the backward's sums come out the same to the bit.
template <typename Eval, typename Apply>
inline void pipelined(uint32_t m, Eval eval, Apply apply) {
    uint32_t r = m;
    unsigned v = __builtin_ctz(r);  // unsigned: indexes without sign extension
    r &= r - 1;
    __m256 w, e;
    eval(v, w, e);
    while (r) {
        const unsigned vn = __builtin_ctz(r);
        r &= r - 1;
        __m256 wn, en;
        eval(vn, wn, en);
        apply(v, w, e);
        v = vn;
        w = wn;
        e = en;
    }
    apply(v, w, e);
}

// 1 / x for x in [1 - ALPHA_MAX, 1]: the estimate and one Newton step (relative error ~2e-7),
// a third of a division's cost here.
inline __m256 recip(__m256 x) {
    const __m256 r = _mm256_rcp_ps(x);
    return _mm256_mul_ps(r, _mm256_fnmadd_ps(x, r, _mm256_set1_ps(2.0f)));
}

inline float hsum(__m256 v) {
    __m128 s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
    s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    s = _mm_add_ss(s, _mm_movehdup_ps(s));
    return _mm_cvtss_f32(s);
}

// Pixel centres of a tile row's two halves (a function, not a global: a global __m256 would run
// AVX code when the module loads, before available() is asked).
inline void lane_centres(int x0, __m256 out[2]) {
    const __m256 off = _mm256_setr_ps(0.5f, 1.5f, 2.5f, 3.5f, 4.5f, 5.5f, 6.5f, 7.5f);
    out[0] = _mm256_add_ps(off, vset(static_cast<float>(x0)));
    out[1] = _mm256_add_ps(off, vset(static_cast<float>(x0 + 8)));
}

// Each bit r of a 16-bit row mask to bits 2r and 2r + 1 (both halves of row r).
inline uint32_t spread_rows(uint32_t u) {
    u = (u | (u << 8)) & 0x00FF00FFu;
    u = (u | (u << 4)) & 0x0F0F0F0Fu;
    u = (u | (u << 2)) & 0x33333333u;
    u = (u | (u << 1)) & 0x55555555u;
    return u | (u << 1);
}

// The tile's half-rows the ellipse {sigma <= log(op / ALPHA_MIN) + 0.05} reaches, all 16 rows
// at once (bit 2 r + h: half h of row r): the numba forward's per-row interval test (its half
// pixel and 0.05 log-alpha margins), then the halves holding a pixel centre inside. Rows past
// the footprint box of _kernels._footprint may be listed (the margin is in log alpha, the box's
// in pixels): their alpha is below ALPHA_MIN, so they composite nothing. In two parts: a tile
// row's intervals once per Gaussian (the square roots), then per tile along it the comparisons.
struct RowSpan {
    __m256 lo[2], hi[2], ok[2];  // per 8 rows: xs - hw, xs + hw, rem >= 0
};

inline RowSpan row_span(const Prep& p, int y0) {
    const __m256 rows_lo = _mm256_setr_ps(0.5f, 1.5f, 2.5f, 3.5f, 4.5f, 5.5f, 6.5f, 7.5f);
    RowSpan s;
    for (int r = 0; r < 2; ++r) {
        const __m256 pcy = _mm256_add_ps(rows_lo, vset(static_cast<float>(y0 + 8 * r)));
        const __m256 dyr = _mm256_sub_ps(vset(p.my), pcy);
        const __m256 rem = _mm256_fnmadd_ps(_mm256_mul_ps(vset(p.k), dyr), dyr, vset(p.smax_r));
        const __m256 xs = _mm256_fmadd_ps(_mm256_mul_ps(vset(p.cb), dyr), vset(p.ia), vset(p.mx));
        const __m256 hw = _mm256_add_ps(
            _mm256_sqrt_ps(_mm256_max_ps(_mm256_mul_ps(_mm256_mul_ps(vset(2.0f), rem), vset(p.ia)),
                                         _mm256_setzero_ps())),
            vset(0.5f));
        s.lo[r] = _mm256_sub_ps(xs, hw);
        s.hi[r] = _mm256_add_ps(xs, hw);
        s.ok[r] = _mm256_cmp_ps(rem, _mm256_setzero_ps(), _CMP_GE_OQ);
    }
    return s;
}

inline uint32_t reach(const RowSpan& s, int x0, uint32_t row_bits) {
    const __m256 base = vset(static_cast<float>(x0) + 0.5f);
    uint32_t m = 0;
    for (int r = 0; r < 2; ++r) {
        const __m256 lo = _mm256_sub_ps(s.lo[r], base), hi = _mm256_sub_ps(s.hi[r], base);
        // Half h holds lanes 8 h .. 8 h + 7: it is reached where [lo, hi] meets that range.
        const __m256 h0 = _mm256_and_ps(
            s.ok[r], _mm256_and_ps(_mm256_cmp_ps(lo, vset(7.0f), _CMP_LE_OQ),
                                   _mm256_cmp_ps(hi, vset(0.0f), _CMP_GE_OQ)));
        const __m256 h1 = _mm256_and_ps(
            s.ok[r], _mm256_and_ps(_mm256_cmp_ps(lo, vset(15.0f), _CMP_LE_OQ),
                                   _mm256_cmp_ps(hi, vset(8.0f), _CMP_GE_OQ)));
        // Interleaved per row (bit 2 row + h) by lane moves, not bit tricks on the masks:
        // unpack pairs rows {0, 1, 4, 5} and {2, 3, 6, 7}, the 128-bit swaps put them in order.
        const __m256 a = _mm256_unpacklo_ps(h0, h1), b = _mm256_unpackhi_ps(h0, h1);
        const uint32_t lo4 = static_cast<uint32_t>(
            _mm256_movemask_ps(_mm256_permute2f128_ps(a, b, 0x20)));
        const uint32_t hi4 = static_cast<uint32_t>(
            _mm256_movemask_ps(_mm256_permute2f128_ps(a, b, 0x31)));
        m |= (lo4 | hi4 << 8) << (16 * r);
    }
    return m & row_bits;
}

void bin_count_avx2(const BinArgs& B, int n_threads, int64_t* offsets, Binning& S) {
    const int64_t n = B.n, n_tiles = int64_t{B.tiles_x} * B.tiles_y;
    int64_t* first = S.first.get(n + 1);
    first[0] = 0;
    for (int64_t g = 0; g < n; ++g) {
        const int32_t* b = B.rects + 4 * g;
        first[g + 1] = first[g] + (B.radii[g] > 0 ? int64_t{b[2] - b[0]} * (b[3] - b[1]) : 0);
    }
    int32_t* count = S.count.get(n);
    int32_t* tile_of = S.tile_of.get(first[n]);
    uint32_t* mask_of = S.mask_of.get(first[n]);
    constexpr int64_t CHUNK = 512;
    const int chunks = static_cast<int>((n + CHUNK - 1) / CHUNK);
    const int workers = std::max(1, std::min(n_threads, chunks + 1));
    // Bands for the fill: one a thread, where there is enough to fill (a thread start is ~30 us).
    S.bands = n >= 4096 ? std::max(1, std::min(n_threads, 8)) : 1;
    depth_cuts(B, S.bands, S.cuts);
    S.bands = static_cast<int>(S.cuts.size()) + 1;
    const int bands = S.bands;
    S.per_worker.assign(workers * bands * n_tiles, 0);
    // Item 0 is the depth sort (handed out first, so it runs beside the chunks). It allocates,
    // maybe on a worker thread, where an exception would end the process: it is carried back.
    std::exception_ptr sort_failed;
    parallel_for_workers(chunks + 1, workers, [&](int item, int worker) {
        if (item == 0) {
            try {
                S.order = splat::depth_order(B.depths, B.radii, n);
            } catch (...) {
                sort_failed = std::current_exception();
            }
            return;
        }
        const int c = item - 1;
        int64_t* hist_w = S.per_worker.data() + worker * bands * n_tiles;
        for (int64_t g = c * CHUNK; g < std::min(n, (c + 1) * CHUNK); ++g) {
            count[g] = 0;
            const Prep& p = B.prep[g];
            if (B.radii[g] <= 0 || !p.ok) continue;
            const int32_t* b = B.rects + 4 * g;
            int32_t* tiles = tile_of + first[g];
            uint32_t* ms = mask_of + first[g];
            int w = 0;  // pair j is written at w <= j: inside g's own range
            for (int ty = b[1]; ty < b[3]; ++ty) {
                const int y0 = ty * TILE;
                const uint32_t rows = spread_rows((1u << std::min(TILE, B.height - y0)) - 1u);
                const RowSpan span = row_span(p, y0);
                for (int tx = b[0]; tx < b[2]; ++tx) {
                    const int x0 = tx * TILE;
                    const uint32_t m = reach(span, x0, x0 + 8 < B.width ? rows : rows & 0x55555555u);
                    tiles[w] = ty * B.tiles_x + tx;
                    ms[w] = m;
                    w += m != 0;
                }
            }
            count[g] = w;
            int64_t* hist = hist_w + (bands > 1 ? band_of(S.cuts, B.depths[g]) : 0) * n_tiles;
            for (int j = 0; j < w; ++j) ++hist[tiles[j]];
        }
    });
    if (sort_failed) std::rethrow_exception(sort_failed);
    offsets[0] = 0;
    for (int64_t t = 0; t < n_tiles; ++t) {
        int64_t c = 0;
        for (int wb = 0; wb < workers * bands; ++wb) c += S.per_worker[wb * n_tiles + t];
        offsets[t + 1] = offsets[t] + c;
    }
}

// A half-row of the forward's tile: its 8 pixels' T (negative: ended), last index and colour.
// One record per half-row, so a half-row's state is one pointer and constant offsets (the
// separate arrays cost a register or a reload for each).
template <int MAXC>
struct FwdHalf {
    __m256 t;
    __m256i last;
    __m256 acc[MAXC];
};

// Gaussian-major forward: pairs in depth order, each over the half-rows it reaches (its
// 32-bit mask, bits of finished rows cleared); the tile's state in L1, a record a half-row.
template <int DC>
void fwd_tile(const FwdArgs& A, int t) {
    const int tiles_x = (A.width + TILE - 1) / TILE;
    const int x0 = (t % tiles_x) * TILE, y0 = (t / tiles_x) * TILE;
    const int x1 = std::min(x0 + TILE, A.width), y1 = std::min(y0 + TILE, A.height);
    const int dch = DC > 0 ? DC : A.dch;
    constexpr int MAXC = DC > 0 ? DC : MAX_CHANNELS;
    FwdHalf<MAXC> half[2 * TILE];
    for (int v = 0; v < 2 * TILE; ++v) {
        FwdHalf<MAXC>& h = half[v];
        const __m256 lanes = _mm256_setr_ps(0, 1, 2, 3, 4, 5, 6, 7);
        const __m256 x = _mm256_add_ps(lanes, vset(static_cast<float>(x0 + 8 * (v & 1))));
        h.t = _mm256_blendv_ps(vset(1.0f), vset(-1.0f),  // past the image: ended
                               _mm256_cmp_ps(x, vset(static_cast<float>(x1)), _CMP_GE_OQ));
        h.last = _mm256_setzero_si256();
        for (int d = 0; d < dch; ++d) h.acc[d] = _mm256_setzero_ps();
    }
    uint32_t open = spread_rows((1u << (y1 - y0)) - 1u);  // half-rows with a pixel still open
    for (int v = 0; v < 2 * TILE; ++v)
        if (x0 + 8 * (v & 1) >= x1) open &= ~(1u << v);
    const int64_t start = A.offsets[t], end = A.offsets[t + 1];
    const __m256 zero = _mm256_setzero_ps(), one = vset(1.0f),
                 amax = vset(ALPHA_MAX), amin = vset(static_cast<float>(ALPHA_MIN)),
                 teps = vset(T_EPS);
    __m256 pcx_h[2];
    lane_centres(x0, pcx_h);
    constexpr int64_t AHEAD = 8;
    for (int64_t k = start; k < end && open; ++k) {
        if (k + AHEAD < end) {
            const int ga = A.ids[k + AHEAD];
            _mm_prefetch(reinterpret_cast<const char*>(A.prep + ga), _MM_HINT_T0);
            _mm_prefetch(reinterpret_cast<const char*>(A.colors + static_cast<int64_t>(ga) * dch),
                         _MM_HINT_T0);
        }
        const int g = A.ids[k];
        const Prep& p = A.prep[g];
        const uint32_t m = p.ok ? A.masks[k] & open : 0;
        if (!m) continue;
        const float* col = A.colors + static_cast<int64_t>(g) * dch;
        const __m256i kk = _mm256_set1_epi32(static_cast<int32_t>(k - start + 1));
        uint32_t used = 0, done = 0;
        const PairRows pr = pair_rows(p, pcx_h, y0);
        auto alpha_of = [&](unsigned v, __m256& lw, __m256& a) {
            lw = log2_weight(pr, v);
            a = _mm256_min_ps(amax, weight(pr, lw));
        };
        auto apply = [&](unsigned v, __m256 lw, __m256 a) {
            FwdHalf<MAXC>& h = half[v];
            const __m256 t_old = h.t;
            const __m256 t_new = _mm256_mul_ps(t_old, _mm256_sub_ps(one, a));
            const __m256 live = _mm256_and_ps(
                _mm256_and_ps(_mm256_cmp_ps(lw, pr.lop, _CMP_LE_OQ),
                              _mm256_cmp_ps(a, amin, _CMP_GE_OQ)),
                _mm256_cmp_ps(t_old, zero, _CMP_GT_OQ));
            const __m256 below = _mm256_cmp_ps(t_new, teps, _CMP_LT_OQ);
            const __m256 term = _mm256_and_ps(live, below);
            const __m256 use = _mm256_andnot_ps(below, live);
            const __m256 t_st = _mm256_blendv_ps(
                _mm256_blendv_ps(t_old, _mm256_sub_ps(zero, t_old), term), t_new, use);
            h.t = t_st;
            h.last = _mm256_blendv_epi8(h.last, kk, _mm256_castps_si256(use));
            const __m256 w = _mm256_and_ps(_mm256_mul_ps(a, t_old), use);
            for (int d = 0; d < dch; ++d)  // the colour by a load: registers for the rest
                h.acc[d] = _mm256_fmadd_ps(w, _mm256_broadcast_ss(col + d), h.acc[d]);
            used |= _mm256_movemask_ps(use) ? 1u << v : 0u;
            if (_mm256_movemask_ps(term))  // a pixel ended here (rare): is the half-row done?
                done |= static_cast<uint32_t>(
                            _mm256_movemask_ps(_mm256_cmp_ps(t_st, zero, _CMP_GT_OQ)) == 0) << v;
        };
        pipelined(m, alpha_of, apply);
        A.half_used[k] |= used;
        open &= ~done;
    }
    for (int v = 0; v < 2 * (y1 - y0); ++v) {
        const int py = y0 + v / 2, px0 = x0 + 8 * (v & 1), lanes = std::min(8, x1 - px0);
        if (lanes <= 0) continue;
        const FwdHalf<MAXC>& h = half[v];
        alignas(32) float tv[8], cv[MAXC][8];
        alignas(32) int32_t lv[8];
        _mm256_store_ps(tv, h.t);
        _mm256_store_si256(reinterpret_cast<__m256i*>(lv), h.last);
        for (int d = 0; d < dch; ++d) _mm256_store_ps(cv[d], h.acc[d]);
        const int64_t o0 = static_cast<int64_t>(py) * A.width + px0;
        for (int l = 0; l < lanes; ++l) {
            A.out_t[o0 + l] = std::fabs(tv[l]);
            A.out_last[o0 + l] = lv[l];
            for (int d = 0; d < dch; ++d) A.out_color[(o0 + l) * dch + d] = cv[d][l];
        }
    }
}

// Sums of 8 vectors, lane i of the result = sum of the lanes of v[i].
inline __m256 sum8(const __m256 v[8]) {
    const __m256 t0 = _mm256_hadd_ps(v[0], v[1]), t1 = _mm256_hadd_ps(v[2], v[3]);
    const __m256 t2 = _mm256_hadd_ps(v[4], v[5]), t3 = _mm256_hadd_ps(v[6], v[7]);
    const __m256 u0 = _mm256_hadd_ps(t0, t1), u1 = _mm256_hadd_ps(t2, t3);
    return _mm256_add_ps(_mm256_permute2f128_ps(u0, u1, 0x20),
                         _mm256_permute2f128_ps(u0, u1, 0x31));
}

// A half-row of the backward's tile (a record a half-row, as FwdHalf): T, dL/dalpha_final *
// T_final, the last index, the sum over channels of dL/dcolour * the colour behind, dL/dcolour.
template <int MAXC>
struct BwdHalf {
    __m256 t, tg;
    __m256i last;
    __m256 rest_g;
    __m256 gc[MAXC];
};

// Back to front, Gaussian-major: each pair's gradient stays in registers over the half-rows it
// reaches and is summed once (per half-row sums cost more than the compositing); the tile's T
// and colour-behind live in L1 between pairs. T is rebuilt by dividing by (1 - alpha).
template <int DC>
void bwd_tile(const BwdArgs& A, int t) {
    const int64_t start = A.offsets[t], end = A.offsets[t + 1];
    if (end == start) return;
    const int tiles_x = (A.width + TILE - 1) / TILE;
    const int x0 = (t % tiles_x) * TILE, y0 = (t / tiles_x) * TILE;
    const int x1 = std::min(x0 + TILE, A.width), y1 = std::min(y0 + TILE, A.height);
    const int dch = DC > 0 ? DC : A.dch, gw = 6 + dch;
    constexpr int MAXC = DC > 0 ? DC : MAX_CHANNELS;
    BwdHalf<MAXC> half[2 * TILE];
    int kmax = 0;
    for (int v = 0; v < 2 * TILE; ++v) {
        alignas(32) float tv[8], tgv[8], gcv[MAXC][8];
        alignas(32) int32_t lv[8];
        const int ly = v >> 1;
        for (int l = 0; l < 8; ++l) {
            const int lx = 8 * (v & 1) + l;
            const bool in = x0 + lx < x1 && y0 + ly < y1;
            const int64_t o = static_cast<int64_t>(y0 + ly) * A.width + x0 + lx;
            tv[l] = in ? A.final_t[o] : 1.0f;
            tgv[l] = in ? A.g_alpha[o] * A.final_t[o] : 0.0f;
            lv[l] = in ? A.last[o] : 0;
            kmax = std::max(kmax, static_cast<int>(lv[l]));
            for (int d = 0; d < dch; ++d) gcv[d][l] = in ? A.g_color[o * dch + d] : 0.0f;
        }
        BwdHalf<MAXC>& h = half[v];
        h.t = _mm256_load_ps(tv);
        h.tg = _mm256_load_ps(tgv);
        h.last = _mm256_load_si256(reinterpret_cast<const __m256i*>(lv));
        h.rest_g = _mm256_setzero_ps();
        for (int d = 0; d < dch; ++d) h.gc[d] = _mm256_load_ps(gcv[d]);
    }
    const uint32_t row_bits = spread_rows((1u << (y1 - y0)) - 1u);
    const __m256 zero = _mm256_setzero_ps(), one = vset(1.0f),
                 amax = vset(ALPHA_MAX), amin = vset(static_cast<float>(ALPHA_MIN));
    __m256 pcx_h[2];
    lane_centres(x0, pcx_h);
    constexpr int AHEAD = 8;
    for (int kk = kmax - 1; kk >= 0; --kk) {
        const int64_t k = start + kk;
        float* out = A.g_isect + k * gw;
        if (kk >= AHEAD) {
            const int ga = A.ids[k - AHEAD];
            _mm_prefetch(reinterpret_cast<const char*>(A.prep + ga), _MM_HINT_T0);
            _mm_prefetch(reinterpret_cast<const char*>(A.colors + static_cast<int64_t>(ga) * dch),
                         _MM_HINT_T0);
        }
        const int g = A.ids[k];
        const Prep& p = A.prep[g];
        // A pixel the backward gives pair kk a gradient at is one the forward composited it
        // at (so its last index lies behind kk), so the forward's half-rows are the ones to
        // run: no ellipse test here.
        const uint32_t m = A.half_used[k] & row_bits;
        if (!m) {
            std::fill(out, out + gw, 0.0f);
            continue;
        }
        const float* col = A.colors + static_cast<int64_t>(g) * dch;
        const __m256i kkv = _mm256_set1_epi32(kk);
        __m256 acc[6 + MAXC];
        for (int i = 0; i < gw; ++i) acc[i] = zero;
        const PairRows pr = pair_rows(p, pcx_h, y0);
        // dy^2 per row in memory: the half-rows broadcast dy and dy^2 by loads (a register
        // broadcast is a shuffle on a vector port; bench/README.md, -3 % of the backward).
        alignas(32) float dy2[TILE];
        for (int h = 0; h < 2; ++h) {
            const __m256 dy = _mm256_load_ps(pr.dy + 8 * h);
            _mm256_store_ps(dy2 + 8 * h, _mm256_mul_ps(dy, dy));
        }
        __m256 sum_p[2] = {zero, zero}, sum_py[2] = {zero, zero}, sum_pyy = zero;
        // e = op * exp(-sigma): its sum over the pair's pixels, weighted, is op times the
        // opacity gradient, scaled once at the end.
        auto gauss_of = [&](unsigned v, __m256& lw, __m256& e) {
            lw = log2_weight(pr, v);
            e = weight(pr, lw);
        };
        auto apply = [&](unsigned v, __m256 lw, __m256 e) {
            BwdHalf<MAXC>& hr = half[v];
            const __m256 a_raw = _mm256_min_ps(amax, e);
            const __m256i nl = hr.last;
            const __m256 live = _mm256_and_ps(
                _mm256_castsi256_ps(_mm256_cmpgt_epi32(nl, kkv)),
                _mm256_and_ps(_mm256_cmp_ps(lw, pr.lop, _CMP_LE_OQ),
                              _mm256_cmp_ps(a_raw, amin, _CMP_GE_OQ)));
            const __m256 a = _mm256_and_ps(a_raw, live);
            const __m256 one_a = _mm256_sub_ps(one, a);
            const __m256 inv = recip(one_a);
            const __m256 t_k = _mm256_mul_ps(hr.t, inv);
            hr.t = t_k;
            const __m256 wgt = _mm256_mul_ps(a, t_k);
            // The colours behind enter dL/dalpha only through their sum against dL/dcolour
            // (one array, updated as the colours would be: a G + (1 - a) R).
            __m256 g_dot = zero;  // the pair's colour . dL/dcolour
            for (int d = 0; d < dch; ++d) {
                const __m256 gcd = hr.gc[d];
                acc[6 + d] = _mm256_fmadd_ps(wgt, gcd, acc[6 + d]);
                // the colour broadcast from memory each time: a load, and three registers free
                g_dot = _mm256_fmadd_ps(_mm256_broadcast_ss(col + d), gcd, g_dot);
            }
            const __m256 rg = hr.rest_g;
            const __m256 da = _mm256_fmadd_ps(
                _mm256_sub_ps(g_dot, rg), t_k,
                _mm256_and_ps(_mm256_mul_ps(hr.tg, inv), live));
            hr.rest_g = _mm256_fmadd_ps(a, g_dot, _mm256_mul_ps(one_a, rg));
            // a == ALPHA_MAX: clamped, no gradient to opacity or shape (a == 0: dead); where
            // it is open a == e, so dl_da * a is both the opacity term and -dL/dsigma. Live
            // lanes have a = min(ALPHA_MAX, e) >= ALPHA_MIN > 0: 0 < a < ALPHA_MAX is
            // live and e < ALPHA_MAX.
            const __m256 open = _mm256_and_ps(live, _mm256_cmp_ps(e, amax, _CMP_LT_OQ));
            const __m256 pa = _mm256_and_ps(_mm256_mul_ps(da, a), open);
            const unsigned h = v & 1;
            sum_p[h] = _mm256_add_ps(sum_p[h], pa);
            sum_py[h] = _mm256_fmadd_ps(pa, _mm256_broadcast_ss(pr.dy + (v >> 1)), sum_py[h]);
            sum_pyy = _mm256_fmadd_ps(pa, _mm256_broadcast_ss(dy2 + (v >> 1)), sum_pyy);
        };
        pipelined(m, gauss_of, apply);
        // sigma = (A dx^2 + C dy^2) / 2 + B dx dy with dx a lane's (per half) and dy a
        // half-row's: dL/dsigma's sums weighted by 1 and dy per half, and by dy^2, give every
        // shape gradient, so a half-row adds three terms, not the eleven of the gradients.
        acc[0] = acc[1] = acc[2] = acc[3] = zero;
        const __m256 ca = vset(p.ca), cb = vset(p.cb), cc = vset(p.cc);
        for (int h = 0; h < 2; ++h) {
            const __m256 dx = pr.dx[h], dxu = _mm256_mul_ps(dx, sum_p[h]);
            acc[0] = _mm256_sub_ps(acc[0], _mm256_fmadd_ps(ca, dxu, _mm256_mul_ps(cb, sum_py[h])));
            acc[1] = _mm256_sub_ps(acc[1], _mm256_fmadd_ps(cb, dxu, _mm256_mul_ps(cc, sum_py[h])));
            acc[2] = _mm256_fnmadd_ps(vset(0.5f), _mm256_mul_ps(dxu, dx), acc[2]);
            acc[3] = _mm256_fnmadd_ps(dx, sum_py[h], acc[3]);
        }
        acc[4] = _mm256_mul_ps(vset(-0.5f), sum_pyy);
        acc[5] = _mm256_add_ps(sum_p[0], sum_p[1]);
        if (gw >= 8) {
            _mm256_storeu_ps(out, sum8(acc));
            for (int i = 8; i < gw; ++i) out[i] = hsum(acc[i]);
        } else {
            for (int i = 0; i < gw; ++i) out[i] = hsum(acc[i]);
        }
        out[5] /= p.op;  // the sum was of op * exp(-sigma)
    }
    // Pairs past the deepest contributor of the tile got no contribution.
    std::fill(A.g_isect + (start + kmax) * gw, A.g_isect + end * gw, 0.0f);
}

void raster_fwd_avx2(const FwdArgs& A, int n_threads) {
    const bool rgb = A.dch == 3;
    parallel_for(A.n_tiles, n_threads, [&](int t) {
        if (rgb)
            fwd_tile<3>(A, t);
        else
            fwd_tile<0>(A, t);
    });
}

void raster_bwd_avx2(const BwdArgs& A, int n_threads) {
    const bool rgb = A.dch == 3;
    parallel_for(A.n_tiles, n_threads, [&](int t) {
        if (rgb)
            bwd_tile<3>(A, t);
        else
            bwd_tile<0>(A, t);
    });
}

}  // namespace

#pragma GCC pop_options

// The same kernels with AVX-512 (where the CPU has it): a 16-lane vector is a whole tile row,
// so a pair runs the rows its ellipse reaches in one vector each where AVX2 runs one or two
// halves, and lane masks are mask registers. Per lane the arithmetic is AVX2's, in the same
// order (same pixel centres, exponential and weights): the forward gives the same image to the
// bit, and records the same half-rows, so either backward can replay it. The backward differs
// from AVX2's only in the order of a pair's sums and in 1 / (1 - alpha)'s estimate (14 bits
// before the Newton step, not 12).
#pragma GCC push_options
#pragma GCC target("avx512f,avx2,fma")
// GCC 12 warns that the undefined vectors inside its own AVX-512 intrinsics may be used
// uninitialized (a known false positive of its headers); nothing of ours is.
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"

namespace {
namespace zmm {

inline __m512 vset(float v) { return _mm512_set1_ps(v); }

inline __m512 exp2_neg(__m512 y) {
    const __m512 n = _mm512_roundscale_ps(y, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    const __m512 x = _mm512_sub_ps(y, n);
    const __m512 x2 = _mm512_mul_ps(x, x);
    const __m512 lo = _mm512_fmadd_ps(vset(EXP2_Q[1]), x, vset(EXP2_Q[0]));
    const __m512 hi = _mm512_fmadd_ps(vset(EXP2_Q[4]), x2,
                                      _mm512_fmadd_ps(vset(EXP2_Q[3]), x, vset(EXP2_Q[2])));
    // AVX2's fma(q, x 2^n, 2^n) rounds (1 + q x) 2^n once (x 2^n is exact), as this fma does
    // before the exact scaling: the two agree to the bit.
    return _mm512_scalef_ps(_mm512_fmadd_ps(_mm512_fmadd_ps(x2, hi, lo), x, vset(1.0f)), n);
}

// Pixel centres of a tile row (a function, not a global: see the AVX2 lane_centres).
inline __m512 lane_centres(int x0) {
    const __m512 off = _mm512_setr_ps(0.5f, 1.5f, 2.5f, 3.5f, 4.5f, 5.5f, 6.5f, 7.5f, 8.5f,
                                      9.5f, 10.5f, 11.5f, 12.5f, 13.5f, 14.5f, 15.5f);
    return _mm512_add_ps(off, vset(static_cast<float>(x0)));
}

// What the rows of a pair need, as the AVX2 PairRows: the per-row scalars read back as
// broadcasts from memory matter more here, where 512-bit operations share two vector ports.
struct PairRows {
    __m512 dx, qx;   // mean - pixel centre, -log2(e) A dx^2 / 2 (the whole row)
    __m512 lop, lo;  // as the AVX2 PairRows'
    alignas(64) float dy[TILE], by[TILE], cy[TILE];
};

inline void row_pair(const Prep& p, __m512 pcx, int y0, PairRows& r) {
    r.dx = _mm512_sub_ps(vset(p.mx), pcx);
    r.qx = _mm512_mul_ps(_mm512_mul_ps(vset(-0.5f * LOG2E * p.ca), r.dx), r.dx);
    r.lop = vset(p.lop);
    r.lo = vset(p.lop - 12.0f * LOG2E);
    const __m512 dy = _mm512_sub_ps(vset(p.my), lane_centres(y0));
    _mm512_store_ps(r.dy, dy);
    _mm512_store_ps(r.by, _mm512_mul_ps(vset(-LOG2E * p.cb), dy));
    _mm512_store_ps(r.cy, _mm512_fmadd_ps(_mm512_mul_ps(vset(-0.5f * LOG2E * p.cc), dy), dy,
                                          vset(p.lop)));
}

inline __m512 log2_weight(const PairRows& r, int row) {
    return _mm512_fmadd_ps(r.dx, vset(r.by[row]), _mm512_add_ps(r.qx, vset(r.cy[row])));
}

inline __m512 weight(const PairRows& r, __m512 y) {
    return exp2_neg(_mm512_max_ps(_mm512_min_ps(y, r.lop), r.lo));
}

// The AVX2 kernels' software pipeline (the next row's exponential issued before this row's
// update; updates in bit order): on a Zen 5, forward -5..7 %, backward -4..5 % against two
// evaluations then two updates (bench/README.md, "AVX-512 measured at last, and torch's
// spinning threads"). A copy, not a shared template: one compiled for AVX2 could not inline
// these AVX-512 lambdas.
template <typename Eval, typename Apply>
inline void pipelined(uint32_t m, Eval eval, Apply apply) {
    uint32_t r = m;
    unsigned v = __builtin_ctz(r);
    r &= r - 1;
    __m512 w, e;
    eval(v, w, e);
    while (r) {
        const unsigned vn = __builtin_ctz(r);
        r &= r - 1;
        __m512 wn, en;
        eval(vn, wn, en);
        apply(v, w, e);
        v = vn;
        w = wn;
        e = en;
    }
    apply(v, w, e);
}

inline __m512 recip(__m512 x) {
    const __m512 r = _mm512_rcp14_ps(x);
    return _mm512_mul_ps(r, _mm512_fnmadd_ps(x, r, _mm512_set1_ps(2.0f)));
}

// Half-row bits (2 r + h) of a row's lanes used.
inline uint32_t halves_of(int row, __mmask16 use) {
    const uint32_t u = use;
    return (static_cast<uint32_t>((u & 0xFFu) != 0) << (2 * row)) |
           (static_cast<uint32_t>((u >> 8) != 0) << (2 * row + 1));
}

// Rows (bit r) with a half-row bit set.
inline uint32_t rows_of(uint32_t halves) {
    uint32_t x = (halves | (halves >> 1)) & 0x55555555u;
    x = (x | (x >> 1)) & 0x33333333u;
    x = (x | (x >> 2)) & 0x0F0F0F0Fu;
    x = (x | (x >> 4)) & 0x00FF00FFu;
    return (x | (x >> 8)) & 0x0000FFFFu;
}

// A row of the forward's tile (as AVX2's FwdHalf): T (negative: ended), last index, colour.
template <int MAXC>
struct FwdRow {
    __m512 t;
    __m512i last;
    __m512 acc[MAXC];
};

template <int DC>
void fwd_tile(const FwdArgs& A, int t) {
    const int tiles_x = (A.width + TILE - 1) / TILE;
    const int x0 = (t % tiles_x) * TILE, y0 = (t / tiles_x) * TILE;
    const int x1 = std::min(x0 + TILE, A.width), y1 = std::min(y0 + TILE, A.height);
    const int dch = DC > 0 ? DC : A.dch;
    constexpr int MAXC = DC > 0 ? DC : MAX_CHANNELS;
    FwdRow<MAXC> rows[TILE];
    {
        const __m512 lanes = _mm512_setr_ps(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
        const __mmask16 past =  // lanes past the image never composite
            _mm512_cmp_ps_mask(_mm512_add_ps(lanes, vset(static_cast<float>(x0))),
                               vset(static_cast<float>(x1)), _CMP_GE_OQ);
        for (int r = 0; r < TILE; ++r) {
            rows[r].t = _mm512_mask_blend_ps(past, vset(1.0f), vset(-1.0f));
            rows[r].last = _mm512_setzero_si512();
            for (int d = 0; d < dch; ++d) rows[r].acc[d] = _mm512_setzero_ps();
        }
    }
    uint32_t open = (1u << (y1 - y0)) - 1u;  // rows with a pixel still open
    const int64_t start = A.offsets[t], end = A.offsets[t + 1];
    const __m512 zero = _mm512_setzero_ps(), one = vset(1.0f), amax = vset(ALPHA_MAX),
                 amin = vset(static_cast<float>(ALPHA_MIN)), teps = vset(T_EPS);
    const __m512 pcx = lane_centres(x0);
    constexpr int64_t AHEAD = 8;
    for (int64_t k = start; k < end && open; ++k) {
        if (k + AHEAD < end) {
            const int ga = A.ids[k + AHEAD];
            _mm_prefetch(reinterpret_cast<const char*>(A.prep + ga), _MM_HINT_T0);
            _mm_prefetch(reinterpret_cast<const char*>(A.colors + static_cast<int64_t>(ga) * dch),
                         _MM_HINT_T0);
        }
        const int g = A.ids[k];
        const Prep& p = A.prep[g];
        const uint32_t m = p.ok ? rows_of(A.masks[k]) & open : 0;
        if (!m) continue;
        const float* col = A.colors + static_cast<int64_t>(g) * dch;
        const __m512i kk = _mm512_set1_epi32(static_cast<int32_t>(k - start + 1));
        __m512 cd[MAXC];
        for (int d = 0; d < dch; ++d) cd[d] = vset(col[d]);
        uint32_t used = 0, done = 0;
        PairRows pr;
        row_pair(p, pcx, y0, pr);
        auto alpha_of = [&](int row, __m512& lw, __m512& a) {
            lw = log2_weight(pr, row);
            a = _mm512_min_ps(amax, weight(pr, lw));
        };
        auto apply = [&](int row, __m512 lw, __m512 a) {
            FwdRow<MAXC>& rw = rows[row];
            const __m512 t_old = rw.t;
            const __m512 t_new = _mm512_mul_ps(t_old, _mm512_sub_ps(one, a));
            __mmask16 live = _mm512_cmp_ps_mask(lw, pr.lop, _CMP_LE_OQ);
            live = _mm512_mask_cmp_ps_mask(live, a, amin, _CMP_GE_OQ);
            live = _mm512_mask_cmp_ps_mask(live, t_old, zero, _CMP_GT_OQ);
            const __mmask16 below = _mm512_cmp_ps_mask(t_new, teps, _CMP_LT_OQ);
            const __mmask16 term = live & below, use = live & static_cast<__mmask16>(~below);
            const __m512 t_st = _mm512_mask_blend_ps(
                use, _mm512_mask_blend_ps(term, t_old, _mm512_sub_ps(zero, t_old)), t_new);
            rw.t = t_st;
            rw.last = _mm512_mask_mov_epi32(rw.last, use, kk);
            const __m512 w = _mm512_maskz_mul_ps(use, a, t_old);
            for (int d = 0; d < dch; ++d) rw.acc[d] = _mm512_fmadd_ps(w, cd[d], rw.acc[d]);
            used |= halves_of(row, use);
            if (term)  // a pixel ended here (rare): is the row done?
                done |= static_cast<uint32_t>(_mm512_cmp_ps_mask(t_st, zero, _CMP_GT_OQ) == 0)
                        << row;
        };
        pipelined(m, alpha_of, apply);
        A.half_used[k] |= used;
        open &= ~done;
    }
    for (int py = y0; py < y1; ++py) {
        const FwdRow<MAXC>& rw = rows[py - y0];
        alignas(64) float tv[TILE], cv[MAXC][TILE];
        alignas(64) int32_t lv[TILE];
        _mm512_store_ps(tv, rw.t);
        _mm512_store_si512(lv, rw.last);
        for (int d = 0; d < dch; ++d) _mm512_store_ps(cv[d], rw.acc[d]);
        for (int px = x0; px < x1; ++px) {
            const int l = px - x0;
            const int64_t o = static_cast<int64_t>(py) * A.width + px;
            A.out_t[o] = std::fabs(tv[l]);
            A.out_last[o] = lv[l];
            for (int d = 0; d < dch; ++d) A.out_color[o * dch + d] = cv[d][l];
        }
    }
}

inline __m256 fold(__m512 v) {  // the 8 pair sums of a row's 16 lanes
    return _mm256_add_ps(_mm512_castps512_ps256(v),
                         _mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(v), 1)));
}

// A row of the backward's tile (as AVX2's BwdHalf).
template <int MAXC>
struct BwdRow {
    __m512 t, tg;
    __m512i last;
    __m512 rest_g;
    __m512 gc[MAXC];
};

template <int DC>
void bwd_tile(const BwdArgs& A, int t) {
    const int64_t start = A.offsets[t], end = A.offsets[t + 1];
    if (end == start) return;
    const int tiles_x = (A.width + TILE - 1) / TILE;
    const int x0 = (t % tiles_x) * TILE, y0 = (t / tiles_x) * TILE;
    const int x1 = std::min(x0 + TILE, A.width), y1 = std::min(y0 + TILE, A.height);
    const int dch = DC > 0 ? DC : A.dch, gw = 6 + dch;
    constexpr int MAXC = DC > 0 ? DC : MAX_CHANNELS;
    BwdRow<MAXC> rows[TILE];
    int kmax = 0;
    for (int r = 0; r < TILE; ++r) {
        alignas(64) float tv[TILE], tgv[TILE], gcv[MAXC][TILE];
        alignas(64) int32_t lv[TILE];
        for (int lx = 0; lx < TILE; ++lx) {
            const bool in = x0 + lx < x1 && y0 + r < y1;
            const int64_t o = static_cast<int64_t>(y0 + r) * A.width + x0 + lx;
            tv[lx] = in ? A.final_t[o] : 1.0f;
            tgv[lx] = in ? A.g_alpha[o] * A.final_t[o] : 0.0f;
            lv[lx] = in ? A.last[o] : 0;
            kmax = std::max(kmax, static_cast<int>(lv[lx]));
            for (int d = 0; d < dch; ++d) gcv[d][lx] = in ? A.g_color[o * dch + d] : 0.0f;
        }
        BwdRow<MAXC>& rw = rows[r];
        rw.t = _mm512_load_ps(tv);
        rw.tg = _mm512_load_ps(tgv);
        rw.last = _mm512_load_si512(lv);
        rw.rest_g = _mm512_setzero_ps();
        for (int d = 0; d < dch; ++d) rw.gc[d] = _mm512_load_ps(gcv[d]);
    }
    const uint32_t row_bits = (1u << (y1 - y0)) - 1u;
    const __m512 zero = _mm512_setzero_ps(), one = vset(1.0f),
                 amax = vset(ALPHA_MAX), amin = vset(static_cast<float>(ALPHA_MIN));
    const __m512 pcx = lane_centres(x0);
    constexpr int AHEAD = 8;
    for (int kk = kmax - 1; kk >= 0; --kk) {
        const int64_t k = start + kk;
        float* out = A.g_isect + k * gw;
        if (kk >= AHEAD) {
            const int ga = A.ids[k - AHEAD];
            _mm_prefetch(reinterpret_cast<const char*>(A.prep + ga), _MM_HINT_T0);
            _mm_prefetch(reinterpret_cast<const char*>(A.colors + static_cast<int64_t>(ga) * dch),
                         _MM_HINT_T0);
        }
        const int g = A.ids[k];
        const Prep& p = A.prep[g];
        // The rows holding a half-row the forward composited in; a lane of such a row that the
        // pair did not composite at is dead here too (alpha < ALPHA_MIN, or its pixel ended
        // in front of the pair: last <= kk).
        const uint32_t m = rows_of(A.half_used[k]) & row_bits;
        if (!m) {
            std::fill(out, out + gw, 0.0f);
            continue;
        }
        const float* col = A.colors + static_cast<int64_t>(g) * dch;
        const __m512 ca = vset(p.ca), cb = vset(p.cb), cc = vset(p.cc);
        const __m512i kkv = _mm512_set1_epi32(kk);
        __m512 acc[6 + MAXC];
        for (int i = 0; i < gw; ++i) acc[i] = zero;
        __m512 cd[MAXC];
        for (int d = 0; d < dch; ++d) cd[d] = vset(col[d]);
        PairRows pr;
        row_pair(p, pcx, y0, pr);
        alignas(64) float dyy[TILE];
        _mm512_store_ps(dyy, _mm512_mul_ps(_mm512_load_ps(pr.dy), _mm512_load_ps(pr.dy)));
        __m512 sum_p = zero, sum_py = zero, sum_pyy = zero;
        auto gauss_of = [&](int row, __m512& lw, __m512& e) {
            lw = log2_weight(pr, row);
            e = weight(pr, lw);
        };
        auto apply = [&](int row, __m512 lw, __m512 e) {
            BwdRow<MAXC>& rw = rows[row];
            const __m512 a_raw = _mm512_min_ps(amax, e);
            __mmask16 live = _mm512_cmpgt_epi32_mask(rw.last, kkv);
            live = _mm512_mask_cmp_ps_mask(live, lw, pr.lop, _CMP_LE_OQ);
            live = _mm512_mask_cmp_ps_mask(live, a_raw, amin, _CMP_GE_OQ);
            const __m512 a = _mm512_maskz_mov_ps(live, a_raw);
            const __m512 one_a = _mm512_sub_ps(one, a);
            const __m512 inv = recip(one_a);
            const __m512 t_k = _mm512_mul_ps(rw.t, inv);
            rw.t = t_k;
            const __m512 wgt = _mm512_mul_ps(a, t_k);
            __m512 g_dot = zero;  // the pair's colour . dL/dcolour
            for (int d = 0; d < dch; ++d) {
                const __m512 gcd = rw.gc[d];
                acc[6 + d] = _mm512_fmadd_ps(wgt, gcd, acc[6 + d]);
                g_dot = _mm512_fmadd_ps(cd[d], gcd, g_dot);
            }
            const __m512 rg = rw.rest_g;
            const __m512 da = _mm512_fmadd_ps(_mm512_sub_ps(g_dot, rg), t_k,
                                              _mm512_maskz_mul_ps(live, rw.tg, inv));
            rw.rest_g = _mm512_fmadd_ps(a, g_dot, _mm512_mul_ps(one_a, rg));
            // a == ALPHA_MAX: clamped, no gradient to opacity or shape (a == 0: dead); where
            // it is open a == e, so dl_da * a is both the opacity term and -dL/dsigma. Live
            // lanes have a >= ALPHA_MIN > 0: open is live with e < ALPHA_MAX (as AVX2's).
            const __mmask16 open = _mm512_mask_cmp_ps_mask(live, e, amax, _CMP_LT_OQ);
            const __m512 pa = _mm512_maskz_mul_ps(open, da, a);
            sum_p = _mm512_add_ps(sum_p, pa);
            sum_py = _mm512_fmadd_ps(pa, vset(pr.dy[row]), sum_py);
            sum_pyy = _mm512_fmadd_ps(pa, vset(dyy[row]), sum_pyy);
        };
        pipelined(m, gauss_of, apply);
        // sigma = (A dx^2 + C dy^2) / 2 + B dx dy with dx a lane's and dy a row's: over the
        // rows, dL/dsigma's sums weighted by 1, dy and dy^2 give every shape gradient, so a
        // row adds three terms, not the eleven operations of the gradients themselves.
        const __m512 dx = pr.dx, dxu = _mm512_mul_ps(dx, sum_p);
        acc[0] = _mm512_sub_ps(zero, _mm512_fmadd_ps(ca, dxu, _mm512_mul_ps(cb, sum_py)));
        acc[1] = _mm512_sub_ps(zero, _mm512_fmadd_ps(cb, dxu, _mm512_mul_ps(cc, sum_py)));
        acc[2] = _mm512_mul_ps(vset(-0.5f), _mm512_mul_ps(dxu, dx));
        acc[3] = _mm512_sub_ps(zero, _mm512_mul_ps(dx, sum_py));
        acc[4] = _mm512_mul_ps(vset(-0.5f), sum_pyy);
        acc[5] = sum_p;
        if (gw >= 8) {
            __m256 f[8];
            for (int i = 0; i < 8; ++i) f[i] = fold(acc[i]);
            _mm256_storeu_ps(out, sum8(f));
            for (int i = 8; i < gw; ++i) out[i] = hsum(fold(acc[i]));
        } else {
            for (int i = 0; i < gw; ++i) out[i] = hsum(fold(acc[i]));
        }
        out[5] /= p.op;
    }
    std::fill(A.g_isect + (start + kmax) * gw, A.g_isect + end * gw, 0.0f);
}

}  // namespace zmm

void raster_fwd_avx512(const FwdArgs& A, int n_threads) {
    const bool rgb = A.dch == 3;
    parallel_for(A.n_tiles, n_threads, [&](int t) {
        if (rgb)
            zmm::fwd_tile<3>(A, t);
        else
            zmm::fwd_tile<0>(A, t);
    });
}

void raster_bwd_avx512(const BwdArgs& A, int n_threads) {
    const bool rgb = A.dch == 3;
    parallel_for(A.n_tiles, n_threads, [&](int t) {
        if (rgb)
            zmm::bwd_tile<3>(A, t);
        else
            zmm::bwd_tile<0>(A, t);
    });
}

}  // namespace

#pragma GCC diagnostic pop
#pragma GCC pop_options

static bool cpu_ok() { return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma"); }
static bool cpu_avx512() { return cpu_ok() && __builtin_cpu_supports("avx512f"); }
#else
namespace {
void bin_count_avx2(const BinArgs&, int, int64_t*, Binning&) {}
void raster_fwd_avx2(const FwdArgs&, int) {}
void raster_bwd_avx2(const BwdArgs&, int) {}
void raster_fwd_avx512(const FwdArgs&, int) {}
void raster_bwd_avx512(const BwdArgs&, int) {}
}  // namespace
static bool cpu_ok() { return false; }
static bool cpu_avx512() { return false; }
#endif

// ---- Python glue: buffers checked for item size, contiguity, writability and length. ----

namespace {

using pybuffer::Buf;

bool get_buf(PyObject* obj, Buf& b, const char* name, Py_ssize_t itemsize, const char* kinds,
             bool writable, Py_ssize_t min_items) {
    return pybuffer::get(obj, b, name, itemsize, kinds, writable, min_items, false);
}

template <typename T>
T* ptr(Buf& b) {
    return static_cast<T*>(b.view.buf);
}

// Shared checks of the two kernels' common inputs; fills the geometry of the call.
struct Common {
    Buf prep, col, offsets, ids;
    Py_ssize_t n = 0, n_isect = 0;
    int n_tiles = 0, dch = 0;
};

bool common(Common& c, PyObject* prep, PyObject* col, PyObject* off, PyObject* ids, int width,
            int height, int dch) {
    if (!cpu_ok()) {
        PyErr_SetString(PyExc_RuntimeError, "this CPU lacks AVX2/FMA: use the numba kernels");
        return false;
    }
    if (width <= 0 || height <= 0 || dch <= 0 || dch > MAX_CHANNELS) {
        PyErr_Format(PyExc_ValueError, "width, height must be positive, channels 1..%d",
                     MAX_CHANNELS);
        return false;
    }
    const int tiles_x = (width + TILE - 1) / TILE, tiles_y = (height + TILE - 1) / TILE;
    c.n_tiles = tiles_x * tiles_y;
    c.dch = dch;
    // bin_pairs' prepared Gaussians: whole records of this build's layout (no pointers in
    // them: any bytes are memory-safe, wrong ones give a wrong image).
    if (!pybuffer::get(prep, c.prep, "prep", 1, "Bbc", false, 0, false)) return false;
    if (c.prep.view.len % sizeof(Prep) != 0) {
        PyErr_SetString(PyExc_ValueError, "prep: not bin_pairs' prepared Gaussians");
        return false;
    }
    c.n = c.prep.view.len / static_cast<Py_ssize_t>(sizeof(Prep));
    if (!get_buf(col, c.col, "colors", 4, "f", false, dch * c.n) ||
        !get_buf(off, c.offsets, "offsets", 8, "lqLQ", false, c.n_tiles + 1) ||
        !get_buf(ids, c.ids, "ids", 4, "i", false, 0))
        return false;
    c.n_isect = c.ids.view.len / 4;
    const int64_t* o = ptr<int64_t>(c.offsets);
    const int32_t* id = ptr<int32_t>(c.ids);
    if (o[0] != 0 || o[c.n_tiles] != c.n_isect) {
        PyErr_SetString(PyExc_ValueError, "offsets must run from 0 to len(ids)");
        return false;
    }
    for (int t = 0; t < c.n_tiles; ++t) {
        if (o[t + 1] < o[t]) {
            PyErr_SetString(PyExc_ValueError, "offsets must not decrease");
            return false;
        }
    }
    for (Py_ssize_t k = 0; k < c.n_isect; ++k) {
        if (id[k] < 0 || id[k] >= c.n) {
            PyErr_SetString(PyExc_ValueError, "ids must index the Gaussians");
            return false;
        }
    }
    return true;
}

// Runs a kernel without the GIL; allocation or thread-start failures come back as MemoryError.
template <typename Args>
PyObject* run(Common& c, Args& A, int n_threads, void (*kernel)(const Args&, int)) {
    bool ok = true;
    Py_BEGIN_ALLOW_THREADS
    try {
        A.prep = ptr<Prep>(c.prep);
        kernel(A, n_threads);
    } catch (const std::exception&) {
        ok = false;
    }
    Py_END_ALLOW_THREADS
    if (!ok) return PyErr_NoMemory();
    Py_RETURN_NONE;
}

// The kernels an ``isa`` argument names: "best" (AVX-512 where the CPU has it, else AVX2),
// "avx2" or "avx512"; nullptr with a Python error for a name or an ISA this CPU lacks.
template <typename Args>
using Kernel = void (*)(const Args&, int);

template <typename Args>
Kernel<Args> pick(const char* isa, Kernel<Args> avx2, Kernel<Args> avx512) {
    const std::string name = isa ? isa : "best";
    if (name == "best") return cpu_avx512() ? avx512 : avx2;
    if (name == "avx2") return avx2;
    if (name == "avx512") {
        if (cpu_avx512()) return avx512;
        PyErr_SetString(PyExc_RuntimeError, "this CPU lacks AVX-512");
        return nullptr;
    }
    PyErr_Format(PyExc_ValueError, "isa must be best, avx2 or avx512, not %s", name.c_str());
    return nullptr;
}

PyObject* py_raster_fwd(PyObject*, PyObject* args) {
    PyObject *prep, *col, *off, *ids, *msk, *oc, *ot, *ol, *ru;
    int width, height, dch, n_threads;
    const char* isa = nullptr;
    if (!PyArg_ParseTuple(args, "OOOOOiiiOOOOi|s", &prep, &col, &off, &ids, &msk, &width,
                          &height, &dch, &oc, &ot, &ol, &ru, &n_threads, &isa))
        return nullptr;
    const Kernel<FwdArgs> kernel = pick<FwdArgs>(isa, raster_fwd_avx2, raster_fwd_avx512);
    if (!kernel) return nullptr;
    Common c;
    if (!common(c, prep, col, off, ids, width, height, dch)) return nullptr;
    const Py_ssize_t npx = static_cast<Py_ssize_t>(width) * height;
    Buf b_m, b_oc, b_ot, b_ol, b_ru;
    if (!pybuffer::get(msk, b_m, "masks", 4, "I", false, c.n_isect, true) ||
        !get_buf(oc, b_oc, "out_color", 4, "f", true, npx * dch) ||
        !get_buf(ot, b_ot, "out_t", 4, "f", true, npx) ||
        !get_buf(ol, b_ol, "out_last", 4, "i", true, npx) ||
        !get_buf(ru, b_ru, "half_used", 4, "I", true, c.n_isect))
        return nullptr;
    FwdArgs A{nullptr, ptr<float>(c.col), ptr<int64_t>(c.offsets), ptr<int32_t>(c.ids),
              ptr<uint32_t>(b_m), c.n_tiles, width, height, dch,
              ptr<float>(b_oc), ptr<float>(b_ot), ptr<int32_t>(b_ol), ptr<uint32_t>(b_ru)};
    return run(c, A, n_threads, kernel);
}

PyObject* py_raster_bwd(PyObject*, PyObject* args) {
    PyObject *prep, *col, *off, *ids, *ft, *lst, *ru, *gcol, *galpha, *gis;
    int width, height, dch, n_threads;
    const char* isa = nullptr;
    if (!PyArg_ParseTuple(args, "OOOOiiiOOOOOOi|s", &prep, &col, &off, &ids, &width, &height,
                          &dch, &ft, &lst, &ru, &gcol, &galpha, &gis, &n_threads, &isa))
        return nullptr;
    const Kernel<BwdArgs> kernel = pick<BwdArgs>(isa, raster_bwd_avx2, raster_bwd_avx512);
    if (!kernel) return nullptr;
    Common c;
    if (!common(c, prep, col, off, ids, width, height, dch)) return nullptr;
    const Py_ssize_t npx = static_cast<Py_ssize_t>(width) * height;
    Buf b_ft, b_l, b_ru, b_gc, b_ga, b_gi;
    if (!get_buf(ft, b_ft, "final_t", 4, "f", false, npx) ||
        !get_buf(lst, b_l, "last", 4, "i", false, npx) ||
        !get_buf(ru, b_ru, "half_used", 4, "I", false, c.n_isect) ||
        !get_buf(gcol, b_gc, "g_color", 4, "f", false, npx * dch) ||
        !get_buf(galpha, b_ga, "g_alpha", 4, "f", false, npx) ||
        !get_buf(gis, b_gi, "g_isect", 4, "f", true, c.n_isect * (6 + dch)))
        return nullptr;
    const int32_t* l = ptr<int32_t>(b_l);
    const int64_t* o = ptr<int64_t>(c.offsets);
    const int tiles_x = (width + TILE - 1) / TILE;
    // last[] indexes into its tile's pairs: out of range would read past the tile.
    for (int py = 0; py < height; ++py) {
        for (int px = 0; px < width; ++px) {
            const int t = (py / TILE) * tiles_x + px / TILE;
            const int32_t v = l[static_cast<int64_t>(py) * width + px];
            if (v < 0 || v > o[t + 1] - o[t]) {
                PyErr_SetString(PyExc_ValueError, "last: index outside its tile's pairs");
                return nullptr;
            }
        }
    }
    BwdArgs A{nullptr, ptr<float>(c.col),
              ptr<int64_t>(c.offsets), ptr<int32_t>(c.ids), c.n_tiles, width, height, dch,
              ptr<float>(b_ft), ptr<int32_t>(b_l), ptr<uint32_t>(b_ru), ptr<float>(b_gc),
              ptr<float>(b_ga), ptr<float>(b_gi)};
    return run(c, A, n_threads, kernel);
}

// bin_pairs(means2d, conics, opacities, rects, depths, radii, width, height, offsets,
// n_threads) -> (ids, masks, prep, rect_pairs): the pairs the forward composites
// (bin_count_avx2, bin_fill), ids and masks as bytearrays of int32 / uint32, offsets filled in
// place, the Gaussians prepared for both kernels, the tile rectangles' pair count.
PyObject* py_bin_pairs(PyObject*, PyObject* args) {
    PyObject *m2, *cn, *op, *prc, *pd, *prad, *poff;
    int width, height, n_threads;
    if (!PyArg_ParseTuple(args, "OOOOOOiiOi", &m2, &cn, &op, &prc, &pd, &prad, &width, &height,
                          &poff, &n_threads))
        return nullptr;
    if (!cpu_ok()) {
        PyErr_SetString(PyExc_RuntimeError, "this CPU lacks AVX2/FMA: use the numba kernels");
        return nullptr;
    }
    if (width <= 0 || height <= 0) {
        PyErr_SetString(PyExc_ValueError, "width and height must be positive");
        return nullptr;
    }
    const int tiles_x = (width + TILE - 1) / TILE, tiles_y = (height + TILE - 1) / TILE;
    Buf b_op, b_m2, b_cn, b_rc, b_d, b_rad, b_off;
    if (!pybuffer::get(op, b_op, "opacities", 4, "f", false, 0, false)) return nullptr;
    const Py_ssize_t n = b_op.items();
    if (!pybuffer::get(m2, b_m2, "means2d", 4, "f", false, 2 * n, true) ||
        !pybuffer::get(cn, b_cn, "conics", 4, "f", false, 3 * n, true) ||
        !pybuffer::get(prc, b_rc, "rects", 4, "i", false, 4 * n, true) ||
        !pybuffer::get(pd, b_d, "depths", 4, "f", false, n, true) ||
        !pybuffer::get(prad, b_rad, "radii", 4, "i", false, n, true) ||
        !pybuffer::get(poff, b_off, "offsets", 8, "lqLQ", true,
                       static_cast<Py_ssize_t>(tiles_x) * tiles_y + 1, true))
        return nullptr;
    if (!splat::rects_in_grid(b_rc.as<int32_t>(), b_rad.as<int32_t>(), n, tiles_x, tiles_y)) {
        PyErr_SetString(PyExc_ValueError, "rects must lie inside the tile grid");
        return nullptr;
    }
    thread_local Binning S;
    PyObject* prep = PyByteArray_FromStringAndSize(nullptr, n * static_cast<Py_ssize_t>(sizeof(Prep)));
    if (!prep) return nullptr;
    Prep* pr = reinterpret_cast<Prep*>(PyByteArray_AS_STRING(prep));
    const BinArgs B{pr, b_rc.as<int32_t>(), b_d.as<float>(), b_rad.as<int32_t>(), n, tiles_x,
                    tiles_y, width, height};
    int64_t* offsets = b_off.as<int64_t>();
    bool ok = true;
    Py_BEGIN_ALLOW_THREADS
    try {
        prepare_all(b_m2.as<float>(), b_cn.as<float>(), b_op.as<float>(), n, n_threads, pr);
        bin_count_avx2(B, n_threads, offsets, S);
    } catch (const std::exception&) {
        ok = false;
    }
    Py_END_ALLOW_THREADS
    if (!ok) {
        Py_DECREF(prep);
        return PyErr_NoMemory();
    }
    const Py_ssize_t pairs = static_cast<Py_ssize_t>(offsets[static_cast<int64_t>(tiles_x) * tiles_y]);
    PyObject* ids = PyByteArray_FromStringAndSize(nullptr, pairs * 4);
    PyObject* masks = ids ? PyByteArray_FromStringAndSize(nullptr, pairs * 4) : nullptr;
    if (!masks) {
        Py_XDECREF(ids);
        Py_DECREF(prep);
        return nullptr;
    }
    int32_t* id_out = reinterpret_cast<int32_t*>(PyByteArray_AS_STRING(ids));
    uint32_t* mask_out = reinterpret_cast<uint32_t*>(PyByteArray_AS_STRING(masks));
    Py_BEGIN_ALLOW_THREADS
    try {
        bin_fill(B, offsets, S, id_out, mask_out);
    } catch (const std::exception&) {
        ok = false;
    }
    Py_END_ALLOW_THREADS
    if (!ok) {
        Py_DECREF(ids);
        Py_DECREF(masks);
        Py_DECREF(prep);
        return PyErr_NoMemory();
    }
    const int64_t rect_pairs = S.first.data[n];  // the rectangles' pairs, counted by bin_count
    return Py_BuildValue("(NNNL)", ids, masks, prep, static_cast<long long>(rect_pairs));
}

// reduce_pairs(ids, g_isect, outs): out[g] = the sum of the rows g_isect[k] of g's pairs (ids[k]
// == g) in pair order, 0 where g has none: _kernels.reduce_isect into zeros, to the bit. ``outs``
// holds the N-row arrays whose columns, in order, make up g_isect's W ([N, w], or [N] for one
// column), written whole, so the gradients come out as the arrays the caller returns (torch's
// strided column copies cost ~0.2 ms at 20k Gaussians).
PyObject* py_reduce_pairs(PyObject*, PyObject* args) {
    PyObject *pids, *pgi, *pouts;
    if (!PyArg_ParseTuple(args, "OOO", &pids, &pgi, &pouts)) return nullptr;
    Buf b_ids, b_gi;
    if (!get_buf(pids, b_ids, "ids", 4, "i", false, 0) ||
        !get_buf(pgi, b_gi, "g_isect", 4, "f", false, 0))
        return nullptr;
    PyObject* seq = PySequence_Fast(pouts, "outs must be a sequence of arrays");
    if (!seq) return nullptr;
    constexpr int MAX_OUTS = 8;
    const Py_ssize_t n_outs = PySequence_Fast_GET_SIZE(seq);
    Buf b_out[MAX_OUTS];
    float* out[MAX_OUTS];
    Py_ssize_t cols[MAX_OUTS], n = -1, w = 0;
    bool ok = n_outs >= 1 && n_outs <= MAX_OUTS;
    if (!ok) PyErr_Format(PyExc_ValueError, "outs: 1 to %d arrays", MAX_OUTS);
    for (Py_ssize_t i = 0; ok && i < n_outs; ++i) {
        Buf& b = b_out[i];
        ok = get_buf(PySequence_Fast_GET_ITEM(seq, i), b, "outs", 4, "f", true, 0);
        if (ok && (b.view.ndim < 1 || b.view.ndim > 2 || (n >= 0 && b.view.shape[0] != n))) {
            PyErr_SetString(PyExc_ValueError, "outs: [N, w] or [N] arrays, all of N rows");
            ok = false;
        }
        if (ok) {
            n = b.view.shape[0];
            cols[i] = b.view.ndim == 2 ? b.view.shape[1] : 1;
            out[i] = ptr<float>(b);
            w += cols[i];
        }
    }
    Py_DECREF(seq);
    if (!ok) return nullptr;
    const Py_ssize_t pairs = b_ids.items();
    if (b_gi.view.ndim != 2 || b_gi.view.shape[0] != pairs || b_gi.view.shape[1] != w) {
        PyErr_SetString(PyExc_ValueError,
                        "g_isect [pairs, W] with one row per id, W the outs' columns");
        return nullptr;
    }
    const int32_t* ids = ptr<int32_t>(b_ids);
    for (Py_ssize_t k = 0; k < pairs; ++k) {
        if (ids[k] < 0 || ids[k] >= n) {
            PyErr_SetString(PyExc_ValueError, "ids must index the rows of outs");
            return nullptr;
        }
    }
    const float* gi = ptr<float>(b_gi);
    ok = true;
    Py_BEGIN_ALLOW_THREADS
    try {
        // Rows of W in one array (vector adds, one row a pair), split into outs at the end.
        thread_local Scratch<float> acc_buf;
        float* acc = acc_buf.get(static_cast<size_t>(n * w));
        std::fill(acc, acc + n * w, 0.0f);
        constexpr Py_ssize_t AHEAD = 16;  // the rows are scattered: fetch them ahead
        for (Py_ssize_t k = 0; k < pairs; ++k) {
            if (k + AHEAD < pairs)
                __builtin_prefetch(acc + int64_t{ids[k + AHEAD]} * w, 1);
            float* __restrict o = acc + int64_t{ids[k]} * w;
            const float* __restrict r = gi + k * w;
            for (Py_ssize_t j = 0; j < w; ++j) o[j] += r[j];
        }
        for (Py_ssize_t i = 0, c0 = 0; i < n_outs; c0 += cols[i++]) {
            float* __restrict o = out[i];
            for (Py_ssize_t g = 0; g < n; ++g)
                for (Py_ssize_t j = 0; j < cols[i]; ++j) o[g * cols[i] + j] = acc[g * w + c0 + j];
        }
    } catch (const std::exception&) {
        ok = false;
    }
    Py_END_ALLOW_THREADS
    if (!ok) return PyErr_NoMemory();
    Py_RETURN_NONE;
}

PyObject* py_available(PyObject*, PyObject*) { return PyBool_FromLong(cpu_ok()); }

PyObject* py_isas(PyObject*, PyObject*) {
    if (!cpu_ok()) return PyTuple_New(0);
    return cpu_avx512() ? Py_BuildValue("(ss)", "avx2", "avx512") : Py_BuildValue("(s)", "avx2");
}

PyObject* py_constants(PyObject*, PyObject*) {
    return Py_BuildValue("{s:i,s:i,s:d,s:d,s:d}", "TILE", TILE, "MAX_CHANNELS", MAX_CHANNELS,
                         "ALPHA_MAX",
                         static_cast<double>(ALPHA_MAX), "ALPHA_MIN", ALPHA_MIN, "T_EPS",
                         static_cast<double>(T_EPS));
}

PyMethodDef methods[] = {
    {"bin_pairs", py_bin_pairs, METH_VARARGS,
     "bin_pairs(means2d, conics, opacities, rects, depths, radii, width, height, offsets, "
     "n_threads) -> (ids, masks, prep, rect_pairs): _kernels.bin_tiles without the pairs whose "
     "ellipse reaches no pixel centre, with per pair the half-rows it reaches (bytearrays of "
     "int32 and uint32; offsets filled in place), the Gaussians prepared for the kernels "
     "(prep, a bytearray) and the tile rectangles' pair count."},
    {"raster_fwd", py_raster_fwd, METH_VARARGS,
     "raster_fwd(prep, colors, offsets, ids, masks, width, height, channels, out_color, out_t, "
     "out_last, half_used, n_threads[, isa]): _kernels.raster_fwd with AVX2 or AVX-512 over "
     "bin_pairs' pairs, masks and prep (half_used: uint32 per pair, bit 2 r + h for half h of "
     "tile row r; numba's row_used has bit r)."},
    {"raster_bwd", py_raster_bwd, METH_VARARGS,
     "raster_bwd(prep, colors, offsets, ids, width, height, channels, final_t, last, "
     "half_used, g_color, g_alpha, g_isect, n_threads[, isa]): _kernels.raster_bwd with AVX2 "
     "or AVX-512."},
    {"reduce_pairs", py_reduce_pairs, METH_VARARGS,
     "reduce_pairs(ids, g_isect, outs): _kernels.reduce_isect into zeros (out[g] = the sum of "
     "g's rows of g_isect), written into the arrays outs whose columns make up g_isect's."},
    {"available", py_available, METH_NOARGS, "True where this CPU runs AVX2 and FMA."},
    {"isas", py_isas, METH_NOARGS,
     "The instruction sets this CPU runs the kernels in, for their optional last argument isa "
     "(default \"best\": the last of them)."},
    {"constants", py_constants, METH_NOARGS, "The thresholds compiled in (checked by a test)."},
    {nullptr, nullptr, 0, nullptr}};

PyModuleDef module = {PyModuleDef_HEAD_INIT, "_composite",
                      "AVX2 / AVX-512 compositing kernels of the CPU rasterizer.", -1, methods,
                      nullptr, nullptr, nullptr, nullptr};

}  // namespace

PyMODINIT_FUNC PyInit__composite() { return PyModule_Create(&module); }
