// What the two tile binnings share (_project.cpp's bin_tiles, every pair of a Gaussian's tile
// rectangle; _composite.cpp's bin_pairs, only the pairs its ellipse reaches): the input check
// and the depth order, so both list a tile's Gaussians in the same order.

#pragma once

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <vector>

namespace splat {

// Every visible Gaussian's tile rectangle (x0, y0, x1, y1) inside the tile grid.
inline bool rects_in_grid(const int32_t* rects, const int32_t* radii, int64_t n, int tiles_x,
                          int tiles_y) {
    for (int64_t i = 0; i < n; ++i) {
        const int32_t* b = rects + 4 * i;
        if (radii[i] > 0 && (b[0] < 0 || b[1] < 0 || b[2] > tiles_x || b[3] > tiles_y))
            return false;
    }
    return true;
}

// Visible Gaussians (radius > 0) by increasing depth, ties by index: LSD radix sort of the
// float bits (visible depths are > near > 0, where the bits order like the value), stable, as
// _kernels._depth_order.
inline std::vector<int32_t> depth_order(const float* depths, const int32_t* radii, int64_t n) {
    std::vector<int32_t> idx, tmp;
    idx.reserve(n);
    for (int64_t i = 0; i < n; ++i)
        if (radii[i] > 0) idx.push_back(static_cast<int32_t>(i));
    const size_t m = idx.size();
    tmp.resize(m);
    std::vector<uint32_t> keys(m);
    for (size_t i = 0; i < m; ++i) std::memcpy(&keys[i], depths + idx[i], 4);
    std::vector<uint32_t> ktmp(m);
    for (int shift = 0; shift < 32; shift += 8) {
        size_t cnt[257] = {};
        for (size_t i = 0; i < m; ++i) ++cnt[((keys[i] >> shift) & 255u) + 1];
        if (*std::max_element(cnt + 1, cnt + 257) == m) continue;  // one byte value: no reorder
        for (int b = 0; b < 256; ++b) cnt[b + 1] += cnt[b];
        for (size_t i = 0; i < m; ++i) {
            const size_t to = cnt[(keys[i] >> shift) & 255u]++;
            tmp[to] = idx[i];
            ktmp[to] = keys[i];
        }
        idx.swap(tmp);
        keys.swap(ktmp);
    }
    return idx;
}

}  // namespace splat
