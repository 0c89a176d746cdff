// Matrix products: a raw row-major GEMM on Eigen, gemm_tiled (that GEMM over a fixed 2-D tile grid: the
// Eigen path of the linear and conv layers, ops/panel_gemm.hpp) and a batched matmul with broadcasting
// over leading dims. Work is split over output columns in fixed
// chunks (and over batches), never by thread count, so every element is computed the same way for
// any number of threads.
#pragma once

// threading.hpp defines EIGEN_DONT_PARALLELIZE and must come before Eigen: Eigen's own OpenMP GEMM
// picks its blocking from the thread count, which would break thread-count independence.
#include "forediff/core/threading.hpp"

#include <Eigen/Core>

#include "forediff/core/tensor.hpp"

namespace forediff {

namespace detail {
inline constexpr int64_t kGemmColumnChunk = 256;
}

// C[M,N] = alpha * op(A) op(B) + beta * C, all row-major with leading dimensions lda/ldb/ldc.
// op(A) is A[M,K] (trans_a false) or A^T with A stored [K,M]; likewise op(B) is B[K,N] or B^T of [N,K].
// beta == 0 overwrites C (NaN in C does not leak through).
template <class T>
void gemm(bool trans_a, bool trans_b, int64_t M, int64_t N, int64_t K, T alpha, const T* A, int64_t lda,
          const T* B, int64_t ldb, T beta, T* C, int64_t ldc, bool parallel = true) {
  using RowMat = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
  using ColMat = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::ColMajor>;
  using Outer = Eigen::OuterStride<>;
  if (M == 0 || N == 0) return;
  auto run = [&](int64_t n0, int64_t n1) {
    const int64_t n = n1 - n0;
    Eigen::Map<RowMat, 0, Outer> c(C + n0, M, n, Outer(ldc));
    if (K == 0) {
      if (beta == T(0)) c.setZero(); else c *= beta;
      return;
    }
    auto finish = [&](const auto& a, const auto& b) {
      if (beta == T(0)) {
        c.noalias() = alpha * (a * b);
      } else {
        c *= beta;
        c.noalias() += alpha * (a * b);
      }
    };
    auto with_b = [&](const auto& a) {
      if (!trans_b) {
        finish(a, Eigen::Map<const RowMat, 0, Outer>(B + n0, K, n, Outer(ldb)));
      } else {
        finish(a, Eigen::Map<const ColMat, 0, Outer>(B + n0 * ldb, K, n, Outer(ldb)));
      }
    };
    if (!trans_a) with_b(Eigen::Map<const RowMat, 0, Outer>(A, M, K, Outer(lda)));
    else with_b(Eigen::Map<const ColMat, 0, Outer>(A, M, K, Outer(lda)));
  };
  if (parallel) {
    parallel_for_chunks(N, detail::kGemmColumnChunk, run,
                        2.0 * static_cast<double>(M) * static_cast<double>(N) * static_cast<double>(K));
  } else {
    for (int64_t n0 = 0; n0 < N; n0 += detail::kGemmColumnChunk) run(n0, std::min(N, n0 + detail::kGemmColumnChunk));
  }
}

namespace detail {

inline constexpr int64_t kTileCols = 256;     // gemm's own column chunk
inline constexpr int64_t kTileMinRows = 64;   // never split M below this
inline constexpr int64_t kTileTarget = 16;    // enough tiles to feed a many-core machine

// Rows per tile of a GEMM's (row block, column block) grid: all M rows, unless the col_tiles column
// blocks alone are too few to feed the threads; then blocks of at least kTileMinRows, a multiple of 16.
inline int64_t tile_row_block(int64_t M, int64_t col_tiles) {
  if (col_tiles >= kTileTarget || M <= kTileMinRows) return M;
  const int64_t want_rows = (kTileTarget + col_tiles - 1) / col_tiles;
  return std::max<int64_t>(kTileMinRows, ((M + want_rows - 1) / want_rows + 15) / 16 * 16);
}

// gemm with the work split over a fixed grid of (row block, column block) tiles; each tile is one
// serial Eigen product. Row blocks are only used when the column blocks alone are too few (the DP3
// U-Net has short sequences, so N is often small while M is large). The grid depends on M, N only.
template <class T>
void gemm_tiled(bool trans_a, bool trans_b, int64_t M, int64_t N, int64_t K, T alpha, const T* A, int64_t lda,
                const T* B, int64_t ldb, T beta, T* C, int64_t ldc) {
  if (M == 0 || N == 0) return;
  const int64_t col_tiles = (N + kTileCols - 1) / kTileCols;
  const int64_t mb = tile_row_block(M, col_tiles);
  const int64_t row_tiles = (M + mb - 1) / mb;
  parallel_for_chunks(row_tiles * col_tiles, 1, [&](int64_t t0, int64_t t1) {
    for (int64_t t = t0; t < t1; ++t) {
      const int64_t m0 = (t / col_tiles) * mb, n0 = (t % col_tiles) * kTileCols;
      const int64_t m = std::min(mb, M - m0), n = std::min(kTileCols, N - n0);
      const T* a = trans_a ? A + m0 : A + m0 * lda;
      const T* b = trans_b ? B + n0 * ldb : B + n0;
      gemm<T>(trans_a, trans_b, m, n, K, alpha, a, lda, b, ldb, beta, C + m0 * ldc + n0, ldc, /*parallel=*/false);
    }
  }, 2.0 * static_cast<double>(M) * static_cast<double>(N) * static_cast<double>(K));
}


// A 2-D matrix view of the last two dims usable by gemm: contiguous rows, or a transposed contiguous
// block. Returns a (possibly copied) tensor and whether it is transposed, with its leading dimension.
template <class T>
struct MatrixOperand {
  Tensor<T> tensor;  // [batch..., r, c] data
  bool transposed;
  int64_t ld;
};
template <class T>
MatrixOperand<T> as_matrix_operand(const Tensor<T>& t) {
  const int64_t nd = t.dim();
  const int64_t r = t.size(nd - 2), c = t.size(nd - 1);
  const int64_t sr = t.stride(nd - 2), sc = t.stride(nd - 1);
  if ((sc == 1 || c == 1) && (sr >= c || r == 1)) return {t, false, std::max<int64_t>(sr, c)};
  if ((sr == 1 || r == 1) && (sc >= r || c == 1)) return {t, true, std::max<int64_t>(sc, r)};
  Tensor<T> copy = t.contiguous();
  return {copy, false, c};
}
}  // namespace detail

// Batched matrix product with broadcasting: a [..., n, k] x b [..., k, m] -> [..., n, m]. 1-D operands
// are treated as in torch.matmul (a vector becomes a row / column and that dim is removed after).
template <class T>
Tensor<T> matmul(const Tensor<T>& a_in, const Tensor<T>& b_in) {
  FOREDIFF_CHECK(a_in.dim() >= 1 && b_in.dim() >= 1, "matmul: operands must have at least one dimension, got ",
                 to_string(a_in.shape()), " and ", to_string(b_in.shape()));
  const bool a_vec = a_in.dim() == 1, b_vec = b_in.dim() == 1;
  const Tensor<T> a = a_vec ? a_in.unsqueeze(0) : a_in;
  const Tensor<T> b = b_vec ? b_in.unsqueeze(1) : b_in;
  const int64_t n = a.size(-2), k = a.size(-1), m = b.size(-1);
  FOREDIFF_CHECK(b.size(-2) == k, "matmul: inner dimensions differ: ", to_string(a_in.shape()), " x ",
                 to_string(b_in.shape()));
  const Shape a_batch(a.shape().begin(), a.shape().end() - 2), b_batch(b.shape().begin(), b.shape().end() - 2);
  Shape batch = broadcast_shapes(a_batch, b_batch, "matmul");
  Shape a_full = batch, b_full = batch;
  a_full.insert(a_full.end(), {n, k});
  b_full.insert(b_full.end(), {k, m});
  const auto A = detail::as_matrix_operand(a.expand(a_full));
  const auto B = detail::as_matrix_operand(b.expand(b_full));
  Shape out_shape = batch;
  out_shape.insert(out_shape.end(), {n, m});
  Tensor<T> out = Tensor<T>::uninitialized(out_shape);  // every batch block written with beta = 0
  const int64_t nbatch = shape_numel(batch);
  // Batch index -> element offsets of each operand (broadcast dims have stride 0).
  auto batch_offset = [&](const Tensor<T>& t, int64_t bi) {
    int64_t off = 0;
    for (int64_t d = static_cast<int64_t>(batch.size()) - 1; d >= 0; --d) {
      off += (bi % batch[d]) * t.stride(d);
      bi /= batch[d];
    }
    return off;
  };
  const bool parallel_batches = nbatch > 1;
  auto one = [&](int64_t bi) {
    gemm<T>(A.transposed, B.transposed, n, m, k, T(1), A.tensor.data() + batch_offset(A.tensor, bi), A.ld,
            B.tensor.data() + batch_offset(B.tensor, bi), B.ld, T(0), out.data() + bi * n * m, m,
            !parallel_batches);
  };
  if (parallel_batches) {
    parallel_for_chunks(nbatch, 1, [&](int64_t s, int64_t e) {
      for (int64_t bi = s; bi < e; ++bi) one(bi);
    }, 2.0 * static_cast<double>(nbatch * n) * static_cast<double>(m) * static_cast<double>(k));
  } else {
    one(0);
  }
  if (a_vec && b_vec) return out.reshape(Shape(out_shape.begin(), out_shape.end() - 2));
  if (a_vec) return out.squeeze(-2);
  if (b_vec) return out.squeeze(-1);
  return out;
}

}  // namespace forediff
