// Per-Gaussian stages of the CPU rasterizer in C++: projection, its backward and the tile
// binning with the depth sort, the same computations as project_fwd, project_bwd and bin_tiles
// of worker/splat/_kernels.py (numba stays the fallback where this was not built).
//
// Why code of our own: with compositing in _composite.cpp these numba kernels were 40 % of a
// forward + backward at 256 px / 20k Gaussians (bench/README.md, "The compiled kernels"), most
// of it per-call overhead and scalar code numba did not vectorise. Precision follows the numba
// kernels: camera-space coordinates in float, everything after the rotation in double (their
// Python-float constants promote it), outputs float32. Arrays come through the buffer protocol;
// the GIL is released while the kernels run.

#include "_pybuffer.h"  // worker/ (setup.py include_dirs)
#include "splat/_binning.h"
#include "splat/_parallel.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <exception>
#include <vector>

namespace {

constexpr int TILE = 16;
constexpr double EPS2D = 0.3;  // worker/splat/constants.py (checked from Python)
constexpr double FOV_CLAMP = 0.3;
constexpr int64_t CHUNK = 2048;  // Gaussians per work item

struct Camera {
    float w[9], t[3];  // world-to-camera rotation (row-major) and translation
    double fx, fy, cx, cy;
    int width, height;
    bool ortho;
    double lim_xn, lim_xp, lim_yn, lim_yp;  // constants.fov_limits
};

Camera camera(const float* vm, double fx, double fy, double cx, double cy, int width, int height,
              bool ortho) {
    Camera c{};
    for (int r = 0; r < 3; ++r) {
        for (int k = 0; k < 3; ++k) c.w[3 * r + k] = vm[4 * r + k];
        c.t[r] = vm[4 * r + 3];
    }
    c.fx = fx, c.fy = fy, c.cx = cx, c.cy = cy, c.width = width, c.height = height;
    c.ortho = ortho;
    const double tanx = 0.5 * width / fx, tany = 0.5 * height / fy;
    c.lim_xn = cx / fx + FOV_CLAMP * tanx;
    c.lim_xp = (width - cx) / fx + FOV_CLAMP * tanx;
    c.lim_yn = cy / fy + FOV_CLAMP * tany;
    c.lim_yp = (height - cy) / fy + FOV_CLAMP * tany;
    return c;
}

// The math below is written once for a number type T: double (one Gaussian) or V, four
// Gaussians in the lanes of a GCC vector (SIMD; the compiler picks SSE2 or AVX2 per clone of
// the loops, see ``LOOPS``). Comparisons give bool or lane masks, and ``?:`` selects on both.
// No floating-point contraction (ISO mode), so every lane computes what the scalar code does.
#pragma GCC diagnostic ignored "-Wpsabi"  // V crosses no ABI boundary: all of it is inlined
typedef double V __attribute__((vector_size(32)));
// Everything the loops call is inlined into them, so each clone compiles it for its own target.
#define INLINE inline __attribute__((always_inline))

INLINE double vsqrt(double x) { return std::sqrt(x); }
INLINE V vsqrt(V x) {
    V r;
    for (int l = 0; l < 4; ++l) r[l] = std::sqrt(x[l]);
    return r;
}
template <typename T>
INLINE T vmin(T a, T b) { return b < a ? b : a; }
template <typename T>
INLINE T vmax(T a, T b) { return a < b ? b : a; }

template <typename T>
INLINE void mm(const T* a, const T* b, T* out) {
    for (int r = 0; r < 3; ++r)
        for (int k = 0; k < 3; ++k)
            out[3 * r + k] = a[3 * r] * b[k] + a[3 * r + 1] * b[3 + k] + a[3 * r + 2] * b[6 + k];
}

template <typename T>
INLINE void transpose(const T* a, T* out) {
    for (int r = 0; r < 3; ++r)
        for (int k = 0; k < 3; ++k) out[3 * k + r] = a[3 * r + k];
}

template <typename T>
INLINE void quat_to_rot(T qw, T qx, T qy, T qz, T* r) {
    r[0] = 1.0 - 2.0 * (qy * qy + qz * qz);
    r[1] = 2.0 * (qx * qy - qw * qz);
    r[2] = 2.0 * (qx * qz + qw * qy);
    r[3] = 2.0 * (qx * qy + qw * qz);
    r[4] = 1.0 - 2.0 * (qx * qx + qz * qz);
    r[5] = 2.0 * (qy * qz - qw * qx);
    r[6] = 2.0 * (qx * qz - qw * qy);
    r[7] = 2.0 * (qy * qz + qw * qx);
    r[8] = 1.0 - 2.0 * (qx * qx + qy * qy);
}

// One Gaussian's inputs, read as the numba kernels compute them: the camera point in float,
// the quaternion's norm in float (0: the Gaussian is culled).
struct Input {
    float x, y, z, norm;
    float q[4], s[3];
};

INLINE Input read(const Camera& cam, const float* means, const float* quats, const float* scales,
                  int64_t i) {
    Input in;
    const float* p = means + 3 * i;
    const float* w = cam.w;
    in.x = w[0] * p[0] + w[1] * p[1] + w[2] * p[2] + cam.t[0];
    in.y = w[3] * p[0] + w[4] * p[1] + w[5] * p[2] + cam.t[1];
    in.z = w[6] * p[0] + w[7] * p[1] + w[8] * p[2] + cam.t[2];
    for (int k = 0; k < 4; ++k) in.q[k] = quats[4 * i + k];
    for (int k = 0; k < 3; ++k) in.s[k] = scales[3 * i + k];
    in.norm = std::sqrt(in.q[0] * in.q[0] + in.q[1] * in.q[1] + in.q[2] * in.q[2] +
                        in.q[3] * in.q[3]);
    return in;
}

// What projection and its backward share for a Gaussian: camera point, unit quaternion and
// 1 / |q|, rotation, M = R S, camera covariance, Jacobian rows (j00, j02), (j11, j12) with
// their clamp flags (1: clamped), and the 2D covariance (a, b; b, c).
template <typename T>
struct Geometry {
    T x, y, z, s[3];
    T qw, qx, qy, qz, qn;
    T r[9], m[9], sc[9];
    T j00, j02, j11, j12, clx, cly;
    T a, b, c;
};

INLINE void pack(double& dst, double v, int) { dst = v; }
INLINE void pack(V& dst, double v, int l) { dst[l] = v; }

// Lanes of ``in`` into T; a lane with a zero quaternion or behind the camera gets harmless
// values (its outputs are not used).
template <typename T>
INLINE void load(const Camera& cam, const Input* in, int lanes, Geometry<T>& g) {
    for (int l = 0; l < lanes; ++l) {
        const Input& e = in[l];
        const bool ok = e.norm != 0.0f;
        pack(g.x, e.x, l), pack(g.y, e.y, l);
        pack(g.z, cam.ortho || e.z != 0.0f ? e.z : 1.0f, l);
        const double qn = ok ? 1.0 / e.norm : 1.0;
        pack(g.qn, qn, l);
        pack(g.qw, ok ? e.q[0] * qn : 1.0, l);
        pack(g.qx, ok ? e.q[1] * qn : 0.0, l);
        pack(g.qy, ok ? e.q[2] * qn : 0.0, l);
        pack(g.qz, ok ? e.q[3] * qn : 0.0, l);
        for (int k = 0; k < 3; ++k) pack(g.s[k], e.s[k], l);
    }
}

template <typename T>
INLINE void geometry(const Camera& cam, Geometry<T>& g) {
    quat_to_rot(g.qw, g.qx, g.qy, g.qz, g.r);
    for (int r = 0; r < 3; ++r)
        for (int k = 0; k < 3; ++k) g.m[3 * r + k] = g.r[3 * r + k] * g.s[k];
    T w[9], wm[9], wmt[9];
    for (int i = 0; i < 9; ++i) w[i] = T{} + static_cast<double>(cam.w[i]);
    mm(w, g.m, wm);
    transpose(wm, wmt);
    mm(wm, wmt, g.sc);
    if (cam.ortho) {
        g.j00 = T{} + cam.fx, g.j02 = T{}, g.j11 = T{} + cam.fy, g.j12 = T{};
        g.clx = g.cly = T{};
    } else {
        const T rz = 1.0 / g.z, ux = g.x * rz, uy = g.y * rz;
        const T cx = vmin(T{} + cam.lim_xp, vmax(T{} - cam.lim_xn, ux));
        const T cy = vmin(T{} + cam.lim_yp, vmax(T{} - cam.lim_yn, uy));
        g.j00 = cam.fx * rz, g.j02 = -cam.fx * cx * rz, g.j11 = cam.fy * rz;
        g.j12 = -cam.fy * cy * rz;
        g.clx = cx != ux ? T{} + 1.0 : T{};
        g.cly = cy != uy ? T{} + 1.0 : T{};
    }
    const T* S = g.sc;
    g.a = g.j00 * (g.j00 * S[0] + g.j02 * S[2]) + g.j02 * (g.j00 * S[6] + g.j02 * S[8]) + EPS2D;
    g.b = g.j00 * (g.j11 * S[1] + g.j12 * S[2]) + g.j02 * (g.j11 * S[7] + g.j12 * S[8]);
    g.c = g.j11 * (g.j11 * S[4] + g.j12 * S[5]) + g.j12 * (g.j11 * S[7] + g.j12 * S[8]) + EPS2D;
}

INLINE double lane(double v, int) { return v; }
INLINE double lane(V v, int l) { return v[l]; }

struct FwdOut {
    float* means2d;
    float* conics;
    float* depths;
    int32_t* radii;
    int32_t* rects;
};

// _kernels.project_fwd for Gaussians i0 .. i0 + lanes - 1.
template <typename T>
INLINE void project(const Camera& cam, const float* means, const float* quats,
                    const float* scales, double near, int64_t i0, int lanes, const FwdOut& o) {
    Input in[4];
    for (int l = 0; l < lanes; ++l) in[l] = read(cam, means, quats, scales, i0 + l);
    Geometry<T> g{};
    load(cam, in, lanes, g);
    geometry(cam, g);
    const T det = g.a * g.c - g.b * g.b;
    const T u = cam.ortho ? cam.fx * g.x + cam.cx : cam.fx * g.x / g.z + cam.cx;
    const T v = cam.ortho ? cam.fy * g.y + cam.cy : cam.fy * g.y / g.z + cam.cy;
    const T mid = 0.5 * (g.a + g.c);
    const T root = 3.0 * vsqrt(mid + vsqrt(vmax(T{} + 0.1, mid * mid - det)));
    const T idet = 1.0 / det;
    const T ca = g.c * idet, cb = -g.b * idet, cc = g.a * idet;
    const int tiles_x = (cam.width + TILE - 1) / TILE, tiles_y = (cam.height + TILE - 1) / TILE;
    auto clampi = [](double t, int hi) {
        return static_cast<int>(std::min<double>(std::max(0.0, t), hi));
    };
    for (int l = 0; l < lanes; ++l) {
        const int64_t i = i0 + l;
        o.radii[i] = 0;
        std::fill(o.rects + 4 * i, o.rects + 4 * i + 4, 0);
        o.depths[i] = in[l].z;
        if (in[l].z < near || in[l].norm == 0.0f || !(lane(det, l) > 0.0)) continue;
        const double ul = lane(u, l), vl = lane(v, l), rad = std::ceil(lane(root, l));
        if (ul + rad <= 0 || ul - rad >= cam.width || vl + rad <= 0 || vl - rad >= cam.height)
            continue;
        const int tx0 = clampi(std::floor((ul - rad) / TILE), tiles_x);
        const int tx1 = clampi(std::ceil((ul + rad) / TILE), tiles_x);
        const int ty0 = clampi(std::floor((vl - rad) / TILE), tiles_y);
        const int ty1 = clampi(std::ceil((vl + rad) / TILE), tiles_y);
        if (tx1 <= tx0 || ty1 <= ty0) continue;
        o.means2d[2 * i] = static_cast<float>(ul);
        o.means2d[2 * i + 1] = static_cast<float>(vl);
        o.conics[3 * i] = static_cast<float>(lane(ca, l));
        o.conics[3 * i + 1] = static_cast<float>(lane(cb, l));
        o.conics[3 * i + 2] = static_cast<float>(lane(cc, l));
        o.radii[i] = static_cast<int32_t>(rad);
        int32_t* rc = o.rects + 4 * i;
        rc[0] = tx0, rc[1] = ty0, rc[2] = tx1, rc[3] = ty1;
    }
}

struct BwdIn {
    const float* g_means2d;
    const float* g_conics;
};

struct BwdOut {
    float* g_means;
    float* g_quats;
    float* g_scales;
};

// _kernels.project_bwd for Gaussians i0 .. i0 + lanes - 1 (the caller zeroes culled ones).
template <typename T>
INLINE void project_back(const Camera& cam, const float* means, const float* quats,
                         const float* scales, const BwdIn& gin, int64_t i0, int lanes,
                         const BwdOut& o) {
    Input in[4];
    for (int l = 0; l < lanes; ++l) in[l] = read(cam, means, quats, scales, i0 + l);
    Geometry<T> g{};
    load(cam, in, lanes, g);
    geometry(cam, g);
    T ga{}, gb{}, gc{}, gu{}, gv{};
    for (int l = 0; l < lanes; ++l) {
        const int64_t i = i0 + l;
        pack(ga, gin.g_conics[3 * i], l);
        pack(gb, 0.5 * gin.g_conics[3 * i + 1], l);
        pack(gc, gin.g_conics[3 * i + 2], l);
        pack(gu, gin.g_means2d[2 * i], l);
        pack(gv, gin.g_means2d[2 * i + 1], l);
    }
    const T idet = 1.0 / (g.a * g.c - g.b * g.b);
    const T ia = g.c * idet, ib = -g.b * idet, ic = g.a * idet;
    // conic = inv(cov): dL/dcov = -conic G conic, G the full-matrix gradient of the conic.
    const T x00 = ia * ga + ib * gb, x01 = ia * gb + ib * gc;
    const T x10 = ib * ga + ic * gb, x11 = ib * gb + ic * gc;
    const T h00 = -(x00 * ia + x01 * ib);
    const T h01 = -0.5 * ((x00 * ib + x01 * ic) + (x10 * ia + x11 * ib));
    const T h11 = -(x10 * ib + x11 * ic);
    // cov = J Sc J^T: dSc = J^T H J, dJ = 2 H J Sc; J rows (j00, 0, j02), (0, j11, j12).
    const T hj0[3] = {h00 * g.j00, h01 * g.j11, h00 * g.j02 + h01 * g.j12};
    const T hj1[3] = {h01 * g.j00, h11 * g.j11, h01 * g.j02 + h11 * g.j12};
    const T jt[6] = {g.j00, T{}, T{}, g.j11, g.j02, g.j12};  // rows p of J^T
    T gsc[9];
    for (int p = 0; p < 3; ++p)
        for (int k = 0; k < 3; ++k) gsc[3 * p + k] = jt[2 * p] * hj0[k] + jt[2 * p + 1] * hj1[k];
    T gpx{}, gpy{}, gpz{};
    const T* sc = g.sc;
    if (cam.ortho) {
        gpx = gu * cam.fx;
        gpy = gv * cam.fy;
    } else {
        const T gj00 = 2.0 * (hj0[0] * sc[0] + hj0[1] * sc[3] + hj0[2] * sc[6]);
        const T gj02 = 2.0 * (hj0[0] * sc[2] + hj0[1] * sc[5] + hj0[2] * sc[8]);
        const T gj11 = 2.0 * (hj1[0] * sc[1] + hj1[1] * sc[4] + hj1[2] * sc[7]);
        const T gj12 = 2.0 * (hj1[0] * sc[2] + hj1[1] * sc[5] + hj1[2] * sc[8]);
        const T rz = 1.0 / g.z, rz2 = rz * rz, x = g.x, y = g.y;
        gpz += -(gj00 * cam.fx + gj11 * cam.fy) * rz2;
        // A clamped Jacobian column depends on z only (j02 = -fx c / z).
        const T zx = -g.j02 * rz * gj02, zy = -g.j12 * rz * gj12;
        gpz += g.clx != 0.0 ? zx : 2.0 * cam.fx * x * rz2 * rz * gj02;
        gpx += g.clx != 0.0 ? T{} : -cam.fx * rz2 * gj02;
        gpz += g.cly != 0.0 ? zy : 2.0 * cam.fy * y * rz2 * rz * gj12;
        gpy += g.cly != 0.0 ? T{} : -cam.fy * rz2 * gj12;
        gpx += gu * cam.fx * rz;
        gpy += gv * cam.fy * rz;
        gpz += -(gu * cam.fx * x + gv * cam.fy * y) * rz2;
    }
    T wd[9], wt[9], tmp[9], gsig[9], gmm[9];
    for (int k = 0; k < 9; ++k) wd[k] = T{} + static_cast<double>(cam.w[k]);
    const T gm0 = wd[0] * gpx + wd[3] * gpy + wd[6] * gpz;
    const T gm1 = wd[1] * gpx + wd[4] * gpy + wd[7] * gpz;
    const T gm2 = wd[2] * gpx + wd[5] * gpy + wd[8] * gpz;
    // Sc = W Sigma W^T -> dSigma = W^T dSc W; Sigma = M M^T -> dM = 2 dSigma M.
    transpose(wd, wt);
    mm(wt, gsc, tmp);
    mm(tmp, wd, gsig);
    mm(gsig, g.m, gmm);
    const T* r = g.r;
    T gs[3], gr[9];
    for (int k = 0; k < 3; ++k)
        gs[k] = 2.0 * (gmm[k] * r[k] + gmm[3 + k] * r[3 + k] + gmm[6 + k] * r[6 + k]);
    for (int row = 0; row < 3; ++row)
        for (int k = 0; k < 3; ++k) gr[3 * row + k] = 2.0 * gmm[3 * row + k] * g.s[k];
    const T qw = g.qw, qx = g.qx, qy = g.qy, qz = g.qz;
    const T dw = 2.0 * (qx * (gr[7] - gr[5]) + qy * (gr[2] - gr[6]) + qz * (gr[3] - gr[1]));
    const T dx = 2.0 * (qy * (gr[1] + gr[3]) + qz * (gr[2] + gr[6]) + qw * (gr[7] - gr[5])) -
                 4.0 * qx * (gr[4] + gr[8]);
    const T dy = 2.0 * (qx * (gr[1] + gr[3]) + qw * (gr[2] - gr[6]) + qz * (gr[5] + gr[7])) -
                 4.0 * qy * (gr[0] + gr[8]);
    const T dz = 2.0 * (qw * (gr[3] - gr[1]) + qx * (gr[2] + gr[6]) + qy * (gr[5] + gr[7])) -
                 4.0 * qz * (gr[0] + gr[4]);
    // Through the normalisation q / |q|.
    const T dot = qw * dw + qx * dx + qy * dy + qz * dz;
    const T gq[4] = {(dw - qw * dot) * g.qn, (dx - qx * dot) * g.qn, (dy - qy * dot) * g.qn,
                     (dz - qz * dot) * g.qn};
    for (int l = 0; l < lanes; ++l) {
        const int64_t i = i0 + l;
        if (in[l].norm == 0.0f) continue;  // numba would divide by zero; its radius is 0 anyway
        o.g_means[3 * i] = static_cast<float>(lane(gm0, l));
        o.g_means[3 * i + 1] = static_cast<float>(lane(gm1, l));
        o.g_means[3 * i + 2] = static_cast<float>(lane(gm2, l));
        for (int k = 0; k < 3; ++k) o.g_scales[3 * i + k] = static_cast<float>(lane(gs[k], l));
        for (int k = 0; k < 4; ++k) o.g_quats[4 * i + k] = static_cast<float>(lane(gq[k], l));
    }
}

// The per-Gaussian loops, compiled twice (AVX2 + FMA units, and the baseline x86-64 one; the
// loader picks per CPU). Four Gaussians at a time, the rest one by one.
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define LOOPS __attribute__((target_clones("avx2", "default")))
#else
#define LOOPS
#endif

LOOPS void project_range(const Camera& cam, const float* means, const float* quats,
                         const float* scales, double near, int64_t lo, int64_t hi,
                         const FwdOut& o) {
    int64_t i = lo;
    for (; i + 4 <= hi; i += 4) project<V>(cam, means, quats, scales, near, i, 4, o);
    for (; i < hi; ++i) project<double>(cam, means, quats, scales, near, i, 1, o);
}

// Only Gaussians with a radius run the chain; runs of four of them go through the SIMD lanes.
LOOPS void project_back_range(const Camera& cam, const float* means, const float* quats,
                              const float* scales, const int32_t* radii, const BwdIn& gin,
                              int64_t lo, int64_t hi, const BwdOut& o) {
    std::fill(o.g_means + 3 * lo, o.g_means + 3 * hi, 0.0f);
    std::fill(o.g_quats + 4 * lo, o.g_quats + 4 * hi, 0.0f);
    std::fill(o.g_scales + 3 * lo, o.g_scales + 3 * hi, 0.0f);
    int64_t i = lo;
    while (i < hi) {
        if (radii[i] <= 0) {
            ++i;
            continue;
        }
        if (i + 4 <= hi && radii[i + 1] > 0 && radii[i + 2] > 0 && radii[i + 3] > 0) {
            project_back<V>(cam, means, quats, scales, gin, i, 4, o);
            i += 4;
        } else {
            project_back<double>(cam, means, quats, scales, gin, i, 1, o);
            ++i;
        }
    }
}

template <typename Body>
void over_gaussians(int64_t n, int n_threads, Body body) {
    const int chunks = static_cast<int>((n + CHUNK - 1) / CHUNK);
    splat::parallel_for(chunks, n_threads, [&](int c) {
        body(c * CHUNK, std::min(n, (c + 1) * CHUNK));
    });
}

// ---- Python glue ----

using pybuffer::Buf;

bool get(PyObject* obj, Buf& b, const char* name, Py_ssize_t itemsize, const char* kinds,
         bool writable, Py_ssize_t items) {
    return pybuffer::get(obj, b, name, itemsize, kinds, writable, items, true);
}

// Runs body without the GIL; an allocation or thread failure comes back as MemoryError.
template <typename Body>
PyObject* nogil(Body body) {
    bool ok = true;
    Py_BEGIN_ALLOW_THREADS
    try {
        body();
    } catch (const std::exception&) {
        ok = false;
    }
    Py_END_ALLOW_THREADS
    if (!ok) return PyErr_NoMemory();
    Py_RETURN_NONE;
}

// means [N, 3]: any N, so the other arrays' lengths follow from it.
bool means_buf(PyObject* obj, Buf& m) {
    if (!pybuffer::get(obj, m, "means", 4, "f", false, 0, false)) return false;
    if (m.items() % 3 != 0) {
        PyErr_SetString(PyExc_ValueError, "means: length must be a multiple of 3");
        return false;
    }
    return true;
}

bool camera_args(int width, int height, double fx, double fy) {
    if (width <= 0 || height <= 0 || !(fx > 0.0) || !(fy > 0.0)) {
        PyErr_SetString(PyExc_ValueError, "width, height, fx and fy must be positive");
        return false;
    }
    return true;
}

PyObject* py_project_fwd(PyObject*, PyObject* args) {
    PyObject *pm, *pq, *ps, *pv, *o2, *oc, *od, *orad, *orc;
    double fx, fy, cx, cy, near;
    int width, height, ortho, n_threads;
    if (!PyArg_ParseTuple(args, "OOOOddddiidpOOOOOi", &pm, &pq, &ps, &pv, &fx, &fy, &cx, &cy,
                          &width, &height, &near, &ortho, &o2, &oc, &od, &orad, &orc,
                          &n_threads))
        return nullptr;
    if (!camera_args(width, height, fx, fy)) return nullptr;
    Buf m, q, s, v, b2, bc, bd, br, brc;
    if (!means_buf(pm, m)) return nullptr;
    const Py_ssize_t n = m.items() / 3;
    if (!get(pq, q, "quats", 4, "f", false, 4 * n) ||
        !get(ps, s, "scales", 4, "f", false, 3 * n) || !get(pv, v, "viewmat", 4, "f", false, 16) ||
        !get(o2, b2, "means2d", 4, "f", true, 2 * n) ||
        !get(oc, bc, "conics", 4, "f", true, 3 * n) || !get(od, bd, "depths", 4, "f", true, n) ||
        !get(orad, br, "radii", 4, "i", true, n) || !get(orc, brc, "rects", 4, "i", true, 4 * n))
        return nullptr;
    const Camera cam = camera(v.as<float>(), fx, fy, cx, cy, width, height, ortho != 0);
    const FwdOut o{b2.as<float>(), bc.as<float>(), bd.as<float>(), br.as<int32_t>(),
                   brc.as<int32_t>()};
    const float *pm_ = m.as<float>(), *pq_ = q.as<float>(), *ps_ = s.as<float>();
    return nogil([&] {
        over_gaussians(n, n_threads, [&](int64_t lo, int64_t hi) {
            project_range(cam, pm_, pq_, ps_, near, lo, hi, o);
        });
    });
}

PyObject* py_project_bwd(PyObject*, PyObject* args) {
    PyObject *pm, *pq, *ps, *pv, *prad, *pg2, *pgc, *ogm, *ogq, *ogs;
    double fx, fy, cx, cy;
    int width, height, ortho, n_threads;
    if (!PyArg_ParseTuple(args, "OOOOddddiipOOOOOOi", &pm, &pq, &ps, &pv, &fx, &fy, &cx, &cy,
                          &width, &height, &ortho, &prad, &pg2, &pgc, &ogm, &ogq, &ogs,
                          &n_threads))
        return nullptr;
    if (!camera_args(width, height, fx, fy)) return nullptr;
    Buf m, q, s, v, rad, g2, gc, bm, bq, bs;
    if (!means_buf(pm, m)) return nullptr;
    const Py_ssize_t n = m.items() / 3;
    if (!get(pq, q, "quats", 4, "f", false, 4 * n) ||
        !get(ps, s, "scales", 4, "f", false, 3 * n) || !get(pv, v, "viewmat", 4, "f", false, 16) ||
        !get(prad, rad, "radii", 4, "i", false, n) ||
        !get(pg2, g2, "g_means2d", 4, "f", false, 2 * n) ||
        !get(pgc, gc, "g_conics", 4, "f", false, 3 * n) ||
        !get(ogm, bm, "g_means", 4, "f", true, 3 * n) ||
        !get(ogq, bq, "g_quats", 4, "f", true, 4 * n) ||
        !get(ogs, bs, "g_scales", 4, "f", true, 3 * n))
        return nullptr;
    const Camera cam = camera(v.as<float>(), fx, fy, cx, cy, width, height, ortho != 0);
    const BwdOut o{bm.as<float>(), bq.as<float>(), bs.as<float>()};
    const float *pm_ = m.as<float>(), *pq_ = q.as<float>(), *ps_ = s.as<float>();
    const float *pg2_ = g2.as<float>(), *pgc_ = gc.as<float>();
    const int32_t* r_ = rad.as<int32_t>();
    const BwdIn gin{pg2_, pgc_};
    return nogil([&] {
        over_gaussians(n, n_threads, [&](int64_t lo, int64_t hi) {
            project_back_range(cam, pm_, pq_, ps_, r_, gin, lo, hi, o);
        });
    });
}

// bin_tiles(rects, depths, radii, tiles_x, tiles_y, offsets) -> ids: the (tile, Gaussian)
// pairs counted into ``offsets`` [n_tiles + 1], then, in a bytearray of int32 ids, each
// tile's Gaussians in depth order (tile t owns ids[offsets[t]:offsets[t + 1]]).
PyObject* py_bin_tiles(PyObject*, PyObject* args) {
    PyObject *prc, *pd, *prad, *poff;
    int tiles_x, tiles_y;
    if (!PyArg_ParseTuple(args, "OOOiiO", &prc, &pd, &prad, &tiles_x, &tiles_y, &poff))
        return nullptr;
    if (tiles_x <= 0 || tiles_y <= 0) {
        PyErr_SetString(PyExc_ValueError, "tiles_x and tiles_y must be positive");
        return nullptr;
    }
    Buf rc, d, rad, off;
    if (!pybuffer::get(pd, d, "depths", 4, "f", false, 0, false)) return nullptr;
    const Py_ssize_t n = d.items();
    const int64_t n_tiles = static_cast<int64_t>(tiles_x) * tiles_y;
    if (!get(prc, rc, "rects", 4, "i", false, 4 * n) || !get(prad, rad, "radii", 4, "i", false, n) ||
        !get(poff, off, "offsets", 8, "lqLQ", true, n_tiles + 1))
        return nullptr;
    const int32_t* r = rc.as<int32_t>();
    const int32_t* radii = rad.as<int32_t>();
    if (!splat::rects_in_grid(r, radii, n, tiles_x, tiles_y)) {
        PyErr_SetString(PyExc_ValueError, "rects must lie inside the tile grid");
        return nullptr;
    }
    int64_t* offsets = off.as<int64_t>();
    std::vector<int32_t> ids;
    bool ok = true;
    Py_BEGIN_ALLOW_THREADS
    try {
        std::fill(offsets, offsets + n_tiles + 1, 0);
        for (Py_ssize_t i = 0; i < n; ++i) {
            if (radii[i] <= 0) continue;
            const int32_t* b = r + 4 * i;
            for (int ty = b[1]; ty < b[3]; ++ty)
                for (int tx = b[0]; tx < b[2]; ++tx) ++offsets[ty * tiles_x + tx + 1];
        }
        for (int64_t t = 0; t < n_tiles; ++t) offsets[t + 1] += offsets[t];
        ids.resize(offsets[n_tiles]);
        std::vector<int64_t> cursor(offsets, offsets + n_tiles);
        for (const int32_t i : splat::depth_order(d.as<float>(), radii, n)) {
            const int32_t* b = r + 4 * i;
            for (int ty = b[1]; ty < b[3]; ++ty)
                for (int tx = b[0]; tx < b[2]; ++tx) ids[cursor[ty * tiles_x + tx]++] = i;
        }
    } catch (const std::exception&) {
        ok = false;
    }
    Py_END_ALLOW_THREADS
    if (!ok) return PyErr_NoMemory();
    return PyByteArray_FromStringAndSize(reinterpret_cast<const char*>(ids.data()),
                                         static_cast<Py_ssize_t>(ids.size() * sizeof(int32_t)));
}

PyObject* py_constants(PyObject*, PyObject*) {
    return Py_BuildValue("{s:i,s:d,s:d}", "TILE", TILE, "EPS2D", EPS2D, "FOV_CLAMP", FOV_CLAMP);
}

PyMethodDef methods[] = {
    {"project_fwd", py_project_fwd, METH_VARARGS,
     "project_fwd(means, quats, scales, viewmat, fx, fy, cx, cy, width, height, near, ortho, "
     "means2d, conics, depths, radii, rects, n_threads): _kernels.project_fwd."},
    {"project_bwd", py_project_bwd, METH_VARARGS,
     "project_bwd(means, quats, scales, viewmat, fx, fy, cx, cy, width, height, ortho, radii, "
     "g_means2d, g_conics, g_means, g_quats, g_scales, n_threads): _kernels.project_bwd."},
    {"bin_tiles", py_bin_tiles, METH_VARARGS,
     "bin_tiles(rects, depths, radii, tiles_x, tiles_y, offsets) -> bytearray of int32 ids: "
     "_kernels.bin_tiles, offsets filled in place."},
    {"constants", py_constants, METH_NOARGS, "The constants compiled in (checked by a test)."},
    {nullptr, nullptr, 0, nullptr}};

PyModuleDef module = {PyModuleDef_HEAD_INIT, "_project",
                      "Projection and tile binning of the CPU rasterizer.", -1, methods,
                      nullptr, nullptr, nullptr, nullptr};

}  // namespace

PyMODINIT_FUNC PyInit__project() { return PyModule_Create(&module); }
