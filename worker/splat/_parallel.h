// Work shared out over std::threads for the rasterizer's C++ kernels (_composite.cpp,
// _project.cpp): items handed out one at a time from an atomic counter, so uneven items
// (tiles with many pairs) balance themselves.

#pragma once

#include <algorithm>
#include <atomic>
#include <system_error>
#include <thread>
#include <vector>

namespace splat {

// body(item, worker): worker in [0, min(n_threads, n)) names the thread running the item
// (per-worker scratch; fewer workers run where the system refuses a thread).
template <typename Body>
void parallel_for_workers(int n, int n_threads, Body body) {
    n_threads = std::max(1, std::min(n_threads, n));
    if (n_threads == 1) {
        for (int t = 0; t < n; ++t) body(t, 0);
        return;
    }
    std::atomic<int> next{0};
    auto work = [&](int worker) {
        for (int t = next.fetch_add(1); t < n; t = next.fetch_add(1)) body(t, worker);
    };
    std::vector<std::thread> pool;
    pool.reserve(n_threads - 1);
    try {
        for (int i = 1; i < n_threads; ++i) pool.emplace_back(work, i);
    } catch (const std::system_error&) {
        // No more threads: the ones started and this one share the work.
    }
    work(0);
    for (auto& th : pool) th.join();
}

template <typename Body>
void parallel_for(int n, int n_threads, Body body) {
    parallel_for_workers(n, n_threads, [&](int t, int) { body(t); });
}

}  // namespace splat
