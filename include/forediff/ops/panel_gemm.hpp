// A float GEMM for the training kernels on the AVX-512 panel micro-kernel that the inference plan also
// runs (kernels/avx512_panel_kernel.hpp), chosen at run time where the CPU has AVX-512; elsewhere, and for
// double, the Eigen tiles of gemm_tiled. C = beta C + op(A) op(B), beta 0 or 1.
//
// The micro-kernel multiplies panels (16 values of one depth per 64-byte line) by broadcast scalars of
// columns contiguous in depth. Here the panels hold B (16 output columns of C per line, so a result
// vector is 16 consecutive values of a row of C) and the broadcast columns are A's rows. A is packed once
// per call into rows padded to whole depth chunks (the weight of a convolution: packed once, not once
// per tile), or read in place where its rows are whole chunks and not transposed; each task packs its own
// block of B, a depth block at a time, into panels that stay in cache while every row of A streams past them.
//
// Tasks are (row block, column block) tiles fixed by the shapes; each output value is summed over the
// depth in order, a depth block after the other, by one task: results are bitwise identical for any
// thread count.
#pragma once

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstring>
#include <type_traits>

#include "forediff/core/aligned_buffer.hpp"
#include "forediff/core/threading.hpp"
#include "forediff/kernels/avx512_panel_kernel.hpp"
#include "forediff/kernels/cpu_features.hpp"
#include "forediff/ops/gemm.hpp"

namespace forediff {
namespace detail {

// Depth of one block of B packed by a task, and the most output columns a task takes.
inline constexpr int64_t kPanelGemmDepthBlock = 256;
inline constexpr int64_t kPanelGemmMaxCols = 256;

// The work buffers of the training kernels, kept by the calling thread between calls and grown as
// needed, one per slot: a training step runs the same convolutions and GEMMs every step, and buffers of
// this size freshly allocated are fresh pages each call, which the OS zeroes on first touch at a cost
// comparable to the GEMMs. So each thread holds, per slot, the largest buffer it has needed (conv2d's
// are at most a few times kConvColumnBudget elements; the panel GEMM's A rows are its largest A, its
// panels kPanelGemmDepthBlock x kPanelGemmMaxCols floats). Every element is written before it is read.
// A slot is not re-entered while in use: conv2d (slots kScratchConvColumns, kScratchConvResult) calls
// the panel GEMM (kScratchGemmRows on the calling thread, kScratchGemmPanels in each task), and the
// parallel loops inside only read and write through the pointers.
enum KernelScratchSlot {
  kScratchConvColumns,
  kScratchConvResult,
  kScratchGemmRows,
  kScratchGemmPanels,
  kScratchSlots
};
template <class T>
T* kernel_scratch(KernelScratchSlot slot, int64_t n) {
  thread_local AlignedBuffer<T> buffers[kScratchSlots];
  AlignedBuffer<T>& b = buffers[slot];
  const size_t need = static_cast<size_t>(std::max<int64_t>(1, n));
  if (b.size() < need) b = AlignedBuffer<T>(need, Uninitialized{});
  return b.data();
}

// Whether float GEMMs run on the panel kernels on this CPU.
inline bool panel_gemm_available() {
#if defined(FOREDIFF_AVX512_PANELS_COMPILED)
  return kernels::avx512_features().foundation;
#else
  return false;
#endif
}

#if defined(FOREDIFF_AVX512_PANELS_COMPILED)
// The panel GEMM itself (panel_gemm_available() must hold), kNP panels per micro-kernel call.
template <int kNP = 2>
inline void panel_gemm_impl(bool trans_a, bool trans_b, int64_t M, int64_t N, int64_t K, const float* A,
                            int64_t lda, const float* B, int64_t ldb, float beta, float* C, int64_t ldc,
                            int64_t kc = kPanelGemmDepthBlock) {
  using kernels::block_columns;
  using kernels::Float32Kernel;
  constexpr int64_t kLane = 16, kPairCols = kNP * kLane;
  constexpr size_t kLineBytes = kLane * sizeof(float);
  constexpr int kRowsPerCall = 8;
  if (M == 0 || N == 0) return;
  if (K == 0) {  // an empty sum
    if (beta == 0.0f)
      for (int64_t m = 0; m < M; ++m) std::fill(C + m * ldc, C + m * ldc + N, 0.0f);
    return;
  }
  // A's rows, padded with zeros to whole depth chunks. A transposed A is read 16 rows at a time, one
  // run of 16 contiguous values per depth (a weight gradient's A is the cotangent, deep and tall: read
  // row by row, each of its cache lines would be fetched once per row instead of once).
  const int64_t Kp = (K + kLane - 1) / kLane * kLane;
  // Rows of A whole depth chunks long and not transposed are read in place.
  const bool a_in_place = !trans_a && K == Kp;
  float* a_rows = a_in_place ? nullptr : kernel_scratch<float>(kScratchGemmRows, M * Kp);
  if (!a_in_place)
    parallel_for_chunks(
        M, kLane,
        [&](int64_t m0, int64_t m1) {
          if (trans_a) {
            for (int64_t k = 0; k < K; ++k)
              for (int64_t m = m0; m < m1; ++m) a_rows[m * Kp + k] = A[k * lda + m];
          } else {
            for (int64_t m = m0; m < m1; ++m)
              std::memcpy(a_rows + m * Kp, A + m * lda, static_cast<size_t>(K) * sizeof(float));
          }
          for (int64_t m = m0; m < m1; ++m) std::fill(a_rows + m * Kp + K, a_rows + (m + 1) * Kp, 0.0f);
        },
        static_cast<double>(M) * static_cast<double>(K));

  // Tiles: columns in blocks of whole panel pairs, enough of them to feed the threads; rows split as
  // gemm_tiled does when the column blocks are few.
  const int64_t nb =
      std::min(kPanelGemmMaxCols / kPairCols * kPairCols,
               std::max<int64_t>(2 * kPairCols, ((N + kTileTarget - 1) / kTileTarget + kPairCols - 1) /
                                                    kPairCols * kPairCols));
  const int64_t col_tiles = (N + nb - 1) / nb;
  const int64_t mb = tile_row_block(M, col_tiles);
  const int64_t row_tiles = (M + mb - 1) / mb;
  parallel_for_chunks(
      row_tiles * col_tiles, 1,
      [&](int64_t t0, int64_t t1) {
        float* const panels = kernel_scratch<float>(
            kScratchGemmPanels, std::min(kc, Kp) * std::min(nb, (N + kLane - 1) / kLane * kLane));
        alignas(64) float result[kLane * 24];
        for (int64_t t = t0; t < t1; ++t) {
          const int64_t m0 = (t / col_tiles) * mb, n0 = (t % col_tiles) * nb;
          const int64_t m1 = std::min(M, m0 + mb), n = std::min(nb, N - n0);
          const int64_t npanels = (n + kLane - 1) / kLane;
          for (int64_t k0 = 0; k0 < K; k0 += kc) {
            const int64_t kb = std::min(kc, K - k0), chunks = (kb + kLane - 1) / kLane;
            const int64_t panel_floats = chunks * kLane * kLane;
            // B[k0 .. k0 + kb) x [n0, n0 + n) into panels: line k of panel p holds columns 16 p .. 16 p + 15.
            for (int64_t p = 0; p < npanels; ++p) {
              float* dst = panels + p * panel_floats;
              const int64_t c0 = n0 + p * kLane, valid = std::min(kLane, n0 + n - c0);
              if (valid < kLane || kb < chunks * kLane) std::fill(dst, dst + panel_floats, 0.0f);
              if (trans_b) {
                for (int64_t l = 0; l < valid; ++l) {
                  const float* src = B + (c0 + l) * ldb + k0;
                  for (int64_t k = 0; k < kb; ++k) dst[k * kLane + l] = src[k];
                }
              } else if (valid == kLane) {  // a copy of constant size: inlined, not a library call per line
                for (int64_t k = 0; k < kb; ++k)
                  std::memcpy(dst + k * kLane, B + (k0 + k) * ldb + c0, kLineBytes);
              } else {
                for (int64_t k = 0; k < kb; ++k)
                  std::copy(B + (k0 + k) * ldb + c0, B + (k0 + k) * ldb + c0 + valid, dst + k * kLane);
              }
            }
            const bool overwrite = k0 == 0 && beta == 0.0f;
            const auto* cols = reinterpret_cast<const unsigned char*>((a_in_place ? A : a_rows) + k0);
            // Rows in the fewest calls of near-equal width (64 rows as 8 x 8, not 5 x 12 + 4).
            const int64_t calls = (m1 - m0 + kRowsPerCall - 1) / kRowsPerCall;
            const int64_t row_bytes = (a_in_place ? lda : Kp) * static_cast<int64_t>(sizeof(float)),
                          panel_bytes = panel_floats * 4;
            for (int64_t p = 0; p < npanels; p += kNP) {
              const int np = static_cast<int>(std::min<int64_t>(kNP, npanels - p));
              const auto* w = reinterpret_cast<const unsigned char*>(panels + p * panel_floats);
              for (int64_t call = 0; call < calls; ++call) {
                const int64_t r = m0 + (m1 - m0) * call / calls;
                const int nc = static_cast<int>(m0 + (m1 - m0) * (call + 1) / calls - r);
                const unsigned char* rows = cols + r * row_bytes;
                switch (np) {
                  case 4:
                    if constexpr (kNP >= 4)
                      block_columns<Float32Kernel, 4>(nc, w, panel_bytes, chunks, rows, row_bytes, nullptr,
                                                      result);
                    break;
                  case 3:
                    if constexpr (kNP >= 3)
                      block_columns<Float32Kernel, 3>(nc, w, panel_bytes, chunks, rows, row_bytes, nullptr,
                                                      result);
                    break;
                  case 2:
                    if constexpr (kNP >= 2)
                      block_columns<Float32Kernel, 2>(nc, w, panel_bytes, chunks, rows, row_bytes, nullptr,
                                                      result);
                    break;
                  default:
                    block_columns<Float32Kernel, 1>(nc, w, panel_bytes, chunks, rows, row_bytes, nullptr,
                                                    result);
                    break;
                }
                for (int q = 0; q < np; ++q) {
                  const int64_t c0 = n0 + (p + q) * kLane, valid = std::min(kLane, n0 + n - c0);
                  for (int c = 0; c < nc; ++c) {
                    const float* v = result + kLane * (nc * q + c);
                    float* dst = C + (r + c) * ldc + c0;
                    if (overwrite && valid == kLane)
                      std::memcpy(dst, v, kLineBytes);
                    else if (overwrite)
                      std::copy(v, v + valid, dst);
                    else
                      for (int64_t l = 0; l < valid; ++l) dst[l] += v[l];
                  }
                }
              }
            }
          }
        }
      },
      2.0 * static_cast<double>(M) * static_cast<double>(N) * static_cast<double>(K));
}
inline void panel_gemm(bool trans_a, bool trans_b, int64_t M, int64_t N, int64_t K, const float* A,
                       int64_t lda, const float* B, int64_t ldb, float beta, float* C, int64_t ldc) {
  panel_gemm_impl<2>(trans_a, trans_b, M, N, K, A, lda, B, ldb, beta, C, ldc);
}
#endif

// Whether gemm_fast may take the panel kernels: true unless an EigenGemmGuard is alive, so tests and
// benchmarks can run the float path on gemm_tiled on an AVX-512 CPU to compare the two.
inline std::atomic<bool>& panel_gemm_enabled() {
  static std::atomic<bool> enabled{true};
  return enabled;
}

}  // namespace detail

// While alive, the training kernels' float GEMMs run on gemm_tiled (Eigen) even where the CPU has
// AVX-512, in every thread; the previous setting is restored at the end of the scope.
class EigenGemmGuard {
 public:
  EigenGemmGuard() : previous_(detail::panel_gemm_enabled().exchange(false)) {}
  ~EigenGemmGuard() { detail::panel_gemm_enabled() = previous_; }
  EigenGemmGuard(const EigenGemmGuard&) = delete;
  EigenGemmGuard& operator=(const EigenGemmGuard&) = delete;

 private:
  bool previous_;
};

namespace detail {

// C = beta C + op(A) op(B) (beta 0 or 1) for the training kernels (conv1d, conv_transpose1d, conv2d,
// linear; forward and both gradients): float on the panel kernels where the CPU has AVX-512, else (and
// for double, or under an EigenGemmGuard) gemm_tiled.
template <class T>
void gemm_fast(bool trans_a, bool trans_b, int64_t M, int64_t N, int64_t K, const T* A, int64_t lda,
               const T* B, int64_t ldb, T beta, T* C, int64_t ldc) {
#if defined(FOREDIFF_AVX512_PANELS_COMPILED)
  if constexpr (std::is_same_v<T, float>) {
    if (panel_gemm_available() && panel_gemm_enabled().load(std::memory_order_relaxed))
      return panel_gemm(trans_a, trans_b, M, N, K, A, lda, B, ldb, beta, C, ldc);
  }
#endif
  gemm_tiled<T>(trans_a, trans_b, M, N, K, T(1), A, lda, B, ldb, beta, C, ldc);
}

}  // namespace detail
}  // namespace forediff
