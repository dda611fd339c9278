// Nearest neighbours from a similarity matrix in one pass: each row's k largest entries (value
// and column, largest first, ties by lower column) and each column's largest entry's row (ties
// by lower row) -- what matching_verification._knn got from k argmax passes over the rows and a
// column maximum, the same answer bit for bit (tests/localize/test_nearest.py). Those passes
// cost about as much as the BLAS product that made the matrix.
//
// The AVX2 path skips eight columns at a time while none beats the row's current k-th value;
// a plain loop runs elsewhere. The GIL is released while it runs.

#include "_pybuffer.h"  // worker/ (setup.py include_dirs)

#include <cstdint>
#include <cstring>
#include <limits>

namespace {

constexpr int MAX_K = 64;

// Inserts (v, j) into the descending list (vals, idx) of length k, behind equal values (their
// columns are lower: the row is scanned left to right).
inline void insert(float* vals, int64_t* idx, int k, float v, int64_t j) {
    int p = k - 1;
    while (p > 0 && vals[p - 1] < v) {
        vals[p] = vals[p - 1];
        idx[p] = idx[p - 1];
        --p;
    }
    vals[p] = v;
    idx[p] = j;
}

// Row i's list, emptied.
inline void start_row(int64_t i, int k, int64_t* index, float* best, float*& vals,
                      int64_t*& idx) {
    vals = best + i * k;
    idx = index + i * k;
    for (int q = 0; q < k; ++q) {
        vals[q] = -std::numeric_limits<float>::infinity();
        idx[q] = 0;
    }
}

// Column j of row i in plain code: into the row's list (unconditionally while it fills) and the
// column's maximum (a strictly larger value takes it: ties keep the lower row).
inline void step(float v, int64_t j, int64_t i, int k, int& filled, float* vals, int64_t* idx,
                 float* colmax, int64_t* back) {
    if (filled < k) {
        insert(vals, idx, filled + 1, v, j);
        ++filled;
    } else if (v > vals[k - 1]) {
        insert(vals, idx, k, v, j);
    }
    if (v > colmax[j]) {
        colmax[j] = v;
        back[j] = i;
    }
}

void rows_plain(const float* sim, int64_t n, int64_t m, int k, int64_t* index, float* best,
                float* colmax, int64_t* back) {
    for (int64_t i = 0; i < n; ++i) {
        const float* row = sim + i * m;
        float* vals;
        int64_t* idx;
        start_row(i, k, index, best, vals, idx);
        int filled = 0;
        for (int64_t j = 0; j < m; ++j) step(row[j], j, i, k, filled, vals, idx, colmax, back);
    }
}

}  // namespace

#if defined(__x86_64__) || defined(_M_X64)
#include <immintrin.h>

#pragma GCC push_options
#pragma GCC target("avx2,fma")

namespace {

void rows_avx2(const float* sim, int64_t n, int64_t m, int k, int64_t* index, float* best,
               float* colmax, int64_t* back) {
    const int64_t m8 = m - m % 8;
    for (int64_t i = 0; i < n; ++i) {
        const float* row = sim + i * m;
        float* vals;
        int64_t* idx;
        start_row(i, k, index, best, vals, idx);
        // Plain steps until the list is full and j is a multiple of 8; then eight columns at
        // a time, where only a value above the k-th enters the list.
        int filled = 0;
        int64_t j = 0;
        for (; j < m && (filled < k || j % 8); ++j)
            step(row[j], j, i, k, filled, vals, idx, colmax, back);
        const __m256i iv = _mm256_set1_epi64x(i);
        for (; j < m8; j += 8) {
            const __m256 v = _mm256_loadu_ps(row + j);
            // Column maxima: a strictly larger value takes the column (ties keep the lower row).
            const __m256 cm = _mm256_loadu_ps(colmax + j);
            const __m256 gt = _mm256_cmp_ps(v, cm, _CMP_GT_OQ);
            const int gm = _mm256_movemask_ps(gt);
            if (gm) {
                _mm256_storeu_ps(colmax + j, _mm256_blendv_ps(cm, v, gt));
                const __m256i lo = _mm256_cvtepi32_epi64(
                    _mm256_castsi256_si128(_mm256_castps_si256(gt)));
                const __m256i hi = _mm256_cvtepi32_epi64(
                    _mm256_extracti128_si256(_mm256_castps_si256(gt), 1));
                __m256i* b0 = reinterpret_cast<__m256i*>(back + j);
                __m256i* b1 = reinterpret_cast<__m256i*>(back + j + 4);
                _mm256_storeu_si256(b0, _mm256_blendv_epi8(_mm256_loadu_si256(b0), iv, lo));
                _mm256_storeu_si256(b1, _mm256_blendv_epi8(_mm256_loadu_si256(b1), iv, hi));
            }
            int above = _mm256_movemask_ps(_mm256_cmp_ps(v, _mm256_set1_ps(vals[k - 1]),
                                                         _CMP_GT_OQ));
            while (above) {
                const int b = __builtin_ctz(above);
                const float x = row[j + b];
                if (x > vals[k - 1]) insert(vals, idx, k, x, j + b);  // the bar may have risen
                above &= above - 1;
            }
        }
        for (; j < m; ++j) step(row[j], j, i, k, filled, vals, idx, colmax, back);
    }
}

}  // namespace

#pragma GCC pop_options

static bool avx2_ok() { return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma"); }
#else
namespace {
void rows_avx2(const float* sim, int64_t n, int64_t m, int k, int64_t* index, float* best,
               float* colmax, int64_t* back) {
    rows_plain(sim, n, m, k, index, best, colmax, back);
}
}  // namespace
static bool avx2_ok() { return false; }
#endif

namespace {

using pybuffer::Buf;

bool get(PyObject* obj, Buf& b, const char* name, Py_ssize_t itemsize, const char* kinds,
         bool writable, Py_ssize_t items) {
    return pybuffer::get(obj, b, name, itemsize, kinds, writable, items, true);
}

// nearest(sim, n, m, k, index, best, back): sim [n, m] float32; index [n, k] int64 and best
// [n, k] float32 get each row's k largest (largest first); back [m] int64 each column's argmax.
PyObject* py_nearest(PyObject*, PyObject* args) {
    PyObject *s, *ix, *bs, *bk;
    Py_ssize_t n, m;
    int k;
    if (!PyArg_ParseTuple(args, "OnniOOO", &s, &n, &m, &k, &ix, &bs, &bk)) return nullptr;
    if (n < 1 || m < 1 || k < 1 || k > m || k > MAX_K) {
        PyErr_Format(PyExc_ValueError, "need n, m >= 1 and 1 <= k <= min(m, %d)", MAX_K);
        return nullptr;
    }
    Buf bsim, bix, bbest, bback;
    if (!get(s, bsim, "sim", 4, "f", false, n * m) ||
        !get(ix, bix, "index", 8, "lqLQ", true, n * k) ||
        !get(bs, bbest, "best", 4, "f", true, n * k) ||
        !get(bk, bback, "back", 8, "lqLQ", true, m))
        return nullptr;
    float* colmax = static_cast<float*>(PyMem_RawMalloc(sizeof(float) * m));
    if (!colmax) return PyErr_NoMemory();
    const float* sim = static_cast<const float*>(bsim.view.buf);
    auto* index = static_cast<int64_t*>(bix.view.buf);
    auto* best = static_cast<float*>(bbest.view.buf);
    auto* back = static_cast<int64_t*>(bback.view.buf);
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t j = 0; j < m; ++j) {
        colmax[j] = -std::numeric_limits<float>::infinity();
        back[j] = 0;
    }
    if (avx2_ok())
        rows_avx2(sim, n, m, k, index, best, colmax, back);
    else
        rows_plain(sim, n, m, k, index, best, colmax, back);
    Py_END_ALLOW_THREADS
    PyMem_RawFree(colmax);
    Py_RETURN_NONE;
}

PyMethodDef methods[] = {
    {"nearest", py_nearest, METH_VARARGS,
     "nearest(sim, n, m, k, index, best, back): row top-k and column argmax of sim [n, m]."},
    {nullptr, nullptr, 0, nullptr}};

PyModuleDef module = {PyModuleDef_HEAD_INIT, "_nearest",
                      "Row top-k and column argmax of a similarity matrix in one pass.", -1,
                      methods, nullptr, nullptr, nullptr, nullptr};

}  // namespace

PyMODINIT_FUNC PyInit__nearest() { return PyModule_Create(&module); }
