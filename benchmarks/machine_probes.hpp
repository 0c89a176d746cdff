// The machine limits the benchmarks state their timings against: memory read bandwidth (the floor of a
// GEMM that streams its weights once per call) and the multiply-add rate of the compiled vector path (the
// bound of a GEMM whose weights are reused from cache, as the FMA kernels' at batch 8). Each is the best
// of several passes: a bound is what the machine can do, and on a shared machine the slower passes
// measure the neighbours.
#pragma once

#include <algorithm>
#include <chrono>
#include <cstddef>
#include <cstdint>

#include "forediff/infer/kernels.hpp"

#ifdef _OPENMP
#include <omp.h>
#endif

namespace forediff_bench {

// Inside an OpenMP parallel region: this thread's index and the team size (0 and 1 without OpenMP).
inline int thread_index() {
#ifdef _OPENMP
  return omp_get_thread_num();
#else
  return 0;
#endif
}
inline int team_size() {
#ifdef _OPENMP
  return omp_get_num_threads();
#else
  return 1;
#endif
}

// The best rate of `passes` runs of `pass`, each doing `work` units (bytes, FLOP) and returning a value
// that depends on all of it (kept, so the compiler cannot drop the work).
template <class Pass>
inline double best_rate(int passes, double work, Pass pass) {
  double best = 0;
  volatile float sink = 0;
  for (int p = 0; p < passes; ++p) {
    const auto t0 = std::chrono::steady_clock::now();
    sink = sink + pass();
    best =
        std::max(best, work / std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
  }
  return best;
}

// Streaming read of a buffer far larger than the last-level cache, split over the given threads, with
// software prefetch like the GEMM kernel's (2 KiB ahead here, 1 KiB there). Bytes per second.
inline double probe_bandwidth(int threads, size_t bytes = size_t(1) << 30, int passes = 7) {
  constexpr size_t kBlock = 64;               // floats per step: 4 cache lines, 4 independent vectors
  constexpr uintptr_t kPrefetchBytes = 2048;  // ahead of the read position
  const size_t n = bytes / sizeof(float);
  forediff::infer::AlignedBuffer<float> buf(n);
  for (size_t i = 0; i < n; i += 1024) buf.data()[i] = 1.0f;
  return best_rate(passes, static_cast<double>(bytes), [&] {
    float total = 0;
#pragma omp parallel num_threads(threads) reduction(+ : total)
    {
      const int tid = thread_index(), nt = team_size();
      const size_t b = n * tid / nt, e = n * (tid + 1) / nt;
      float acc[kBlock] = {0};
      const float* d = buf.data();
      for (size_t i = b; i + kBlock <= e; i += kBlock) {
        __builtin_prefetch(reinterpret_cast<const void*>(reinterpret_cast<uintptr_t>(d + i) + kPrefetchBytes),
                           0, 3);
        for (size_t k = 0; k < kBlock; ++k) acc[k] += d[i + k];
      }
      for (size_t k = 0; k < kBlock; ++k) total += acc[k];
    }
    return total;
  });
}

// Multiply-add rate of the vector path the kernels were compiled for (kernel_isa()) with every operand in
// registers: per thread kChains independent accumulators and one vector FMA on each per step (more chains
// than the FMA latency times the FMA units of current x86 cores; few enough for AVX2's 16 registers).
// FLOP per second, a multiply-add counting 2 per lane.
inline double probe_fma_peak(int threads, int passes = 5) {
  namespace d = forediff::infer::detail;
  constexpr int kChains = 12;
  constexpr int64_t kSteps = int64_t(1) << 23;
  alignas(64) float decay[d::kVL], offset[d::kVL], start[kChains][d::kVL];
  for (int l = 0; l < d::kVL; ++l) {
    decay[l] = 0.999999f, offset[l] = 1e-7f;  // every chain tends to 0.1: no overflow, no subnormals
    for (int c = 0; c < kChains; ++c) start[c][l] = 1.0f + 0.01f * static_cast<float>(c + l);
  }
  const double flops = 2.0 * d::kVL * kChains * static_cast<double>(kSteps) * threads;
  return best_rate(passes, flops, [&] {
    float total = 0;
#pragma omp parallel num_threads(threads) reduction(+ : total)
    {
      const d::vec x = d::vload(decay), y = d::vload(offset);
      d::vec acc[kChains];
      for (int c = 0; c < kChains; ++c) acc[c] = d::vload(start[c]);
      for (int64_t s = 0; s < kSteps; ++s)
        for (int c = 0; c < kChains; ++c) acc[c] = d::vfma(acc[c], x, y);
      for (int c = 0; c < kChains; ++c) total += d::vsum(acc[c]);
    }
    return total;
  });
}

}  // namespace forediff_bench
