// Thread count control for forediff's OpenMP kernels. Eigen's own threading is always off: forediff
// splits work itself, in fixed-size chunks, so results are bitwise identical for any thread count.
#pragma once

#include <algorithm>
#include <cstdint>

#include "forediff/core/error.hpp"

#ifdef _OPENMP
#include <omp.h>
#endif

#ifndef EIGEN_DONT_PARALLELIZE
#define EIGEN_DONT_PARALLELIZE
#endif

namespace forediff {

namespace detail {
inline int& thread_setting() {
  static int n = 0;  // 0 = OpenMP's default
  return n;
}
}  // namespace detail

// Number of threads forediff's kernels use (1 without OpenMP).
inline int get_num_threads() {
#ifdef _OPENMP
  int n = detail::thread_setting();
  return n > 0 ? n : omp_get_max_threads();
#else
  return 1;
#endif
}

// The most threads set_num_threads accepts: more than any machine forediff runs on has cores, and few
// enough that a mistyped count cannot ask OpenMP for a team it cannot start.
inline constexpr int kMaxThreads = 1024;

// Sets the thread count for forediff's kernels; n <= 0 restores OpenMP's default.
inline void set_num_threads(int n) {
  FOREDIFF_CHECK(n <= kMaxThreads, "set_num_threads: ", n, " threads is more than the limit of ", kMaxThreads);
  detail::thread_setting() = std::max(0, n);
}

// Sets the thread count for a scope and restores the previous setting on exit.
class ThreadCountGuard {
 public:
  explicit ThreadCountGuard(int n) : previous_(detail::thread_setting()) { set_num_threads(n); }
  ~ThreadCountGuard() { detail::thread_setting() = previous_; }
  ThreadCountGuard(const ThreadCountGuard&) = delete;
  ThreadCountGuard& operator=(const ThreadCountGuard&) = delete;

 private:
  int previous_;
};

// Below this much estimated work (scalar operations, see parallel_for_chunks' `work`) a parallel region
// costs more than it saves: waking threads takes microseconds, and on a loaded machine a woken thread
// may wait a scheduler tick, which made small kernels with 2 threads many times slower than with 1.
inline constexpr double kMinParallelWork = 1 << 18;

// Runs body(begin, end) over [0, n) split into chunks of `chunk` items, in parallel. The split depends
// only on n and chunk, never on the thread count, so a per-chunk computation is reproducible.
// `work` estimates the total cost (about one unit per scalar operation); when it is given (>= 0) and
// below kMinParallelWork the chunks run serially, in order, on the calling thread. That changes which
// thread runs a chunk, never the chunks, so results stay identical.
template <class F>
void parallel_for_chunks(int64_t n, int64_t chunk, F&& body, double work = -1) {
  if (n <= 0) return;
  chunk = std::max<int64_t>(1, chunk);
  const int64_t nchunks = (n + chunk - 1) / chunk;
#ifdef _OPENMP
  const int threads = static_cast<int>(std::min<int64_t>(get_num_threads(), nchunks));
  const bool small = work >= 0 && work < kMinParallelWork;
  if (threads > 1 && !small && !omp_in_parallel()) {
#pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t c = 0; c < nchunks; ++c) body(c * chunk, std::min(n, (c + 1) * chunk));
    return;
  }
#else
  (void)work;
#endif
  for (int64_t c = 0; c < nchunks; ++c) body(c * chunk, std::min(n, (c + 1) * chunk));
}

// parallel_for_chunks with a body for one item: body(i) for every i in [0, n), in order within a chunk.
template <class F>
void parallel_for_each(int64_t n, int64_t chunk, F&& body, double work = -1) {
  parallel_for_chunks(n, chunk, [&body](int64_t i0, int64_t i1) {
    for (int64_t i = i0; i < i1; ++i) body(i);
  }, work);
}

}  // namespace forediff
