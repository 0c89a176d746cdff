// Fully connected layer kernels on plain tensors: linear(x, W, b) = x W^T + b and its backward
// (dx, dW, db). Their GEMMs run on gemm_fast (ops/panel_gemm.hpp: the AVX-512 panel kernel for float
// where the CPU has it, else gemm_tiled), so results are bitwise identical for any thread count.
#pragma once

#include <algorithm>
#include <vector>

#include "forediff/core/tensor.hpp"
#include "forediff/ops/gemm.hpp"
#include "forediff/ops/panel_gemm.hpp"
#include "forediff/ops/reduce.hpp"

namespace forediff {

namespace detail {

// out[j] (+)= sum over rows r of g[r * ld + j], for r in [0, rows), accumulated in double for float:
// fixed blocks of rows (sized from cols only) each sum in row order, then the block sums are added in
// order, so the many-row, few-column case (bias gradients of per-point layers) runs in parallel too.
template <class T>
void column_sums(const T* g, int64_t rows, int64_t cols, int64_t ld, T* out, bool accumulate) {
  using A = accumulate_t<T>;
  if (cols <= 0) return;
  const int64_t rb = std::max<int64_t>(1, 65536 / cols);
  const int64_t nblocks = std::max<int64_t>(1, (rows + rb - 1) / rb);
  std::vector<A> partial(static_cast<size_t>(nblocks * cols), A(0));
  parallel_for_chunks(nblocks, 1, [&](int64_t b0, int64_t b1) {
    for (int64_t blk = b0; blk < b1; ++blk) {
      A* acc = partial.data() + blk * cols;
      const int64_t r_end = std::min(rows, (blk + 1) * rb);
      for (int64_t r = blk * rb; r < r_end; ++r) {
        const T* row = g + r * ld;
        for (int64_t j = 0; j < cols; ++j) acc[j] += static_cast<A>(row[j]);
      }
    }
  }, static_cast<double>(rows) * static_cast<double>(cols));
  for (int64_t j = 0; j < cols; ++j) {
    A s = 0;
    for (int64_t blk = 0; blk < nblocks; ++blk) s += partial[static_cast<size_t>(blk * cols + j)];
    out[j] = static_cast<T>((accumulate ? static_cast<A>(out[j]) : A(0)) + s);
  }
}

}  // namespace detail

// Checks linear's operands: x [..., in], W [out, in], b [out] or undefined.
template <class T>
void check_linear_args(const Tensor<T>& x, const Tensor<T>& W, const Tensor<T>& b, const char* op) {
  FOREDIFF_CHECK(x.defined() && W.defined(), op, ": input and weight must be defined");
  FOREDIFF_CHECK(W.dim() == 2, op, ": weight must be [out_features, in_features], got ", to_string(W.shape()));
  FOREDIFF_CHECK(x.dim() >= 1, op, ": input must have at least one dimension, got ", to_string(x.shape()));
  FOREDIFF_CHECK(x.size(-1) == W.size(1), op, ": input ", to_string(x.shape()), " has ", x.size(-1),
                 " features but weight ", to_string(W.shape()), " expects ", W.size(1));
  if (b.defined())
    FOREDIFF_CHECK(b.dim() == 1 && b.size(0) == W.size(0), op, ": bias must be [", W.size(0), "] for weight ",
                   to_string(W.shape()), ", got ", to_string(b.shape()));
}

// y = x W^T + b with x [..., in], W [out, in] (PyTorch's nn.Linear layout), b [out] or undefined
// (no bias). Returns [..., out], contiguous.
template <class T>
Tensor<T> linear(const Tensor<T>& x, const Tensor<T>& W, const Tensor<T>& b = Tensor<T>()) {
  check_linear_args(x, W, b, "linear");
  const int64_t in = W.size(1), outf = W.size(0);
  const int64_t rows = in > 0 ? x.numel() / in : shape_numel(Shape(x.shape().begin(), x.shape().end() - 1));
  const Tensor<T> xc = x.contiguous(), Wc = W.contiguous();
  Shape out_shape = x.shape();
  out_shape.back() = outf;
  // Written in full: the bias rows below, or the product with beta = 0 (which overwrites).
  Tensor<T> out = Tensor<T>::uninitialized(out_shape);
  T* y = out.data();
  if (b.defined()) {
    // Start from the bias (beta = 1 below) so the product adds onto it in one pass.
    const Tensor<T> bc = b.contiguous();
    const T* bp = bc.data();
    parallel_for_chunks(rows, 256, [&](int64_t r0, int64_t r1) {
      for (int64_t r = r0; r < r1; ++r) std::copy(bp, bp + outf, y + r * outf);
    }, static_cast<double>(rows) * static_cast<double>(outf));
  }
  detail::gemm_fast<T>(false, true, rows, outf, in, xc.data(), in, Wc.data(), in, b.defined() ? T(1) : T(0),
                       y, outf);
  return out;
}

// Gradients of linear for the cotangent g [..., out]. Each output pointer may be null (not needed);
// dx [..., in], dW [out, in], db [out] are new tensors (not accumulated). Only the data the requested
// gradients need is read: W for dx, x for dW; the other may be undefined.
template <class T>
void linear_backward(const Tensor<T>& g, const Tensor<T>& x, const Tensor<T>& W, Tensor<T>* dx, Tensor<T>* dW,
                     Tensor<T>* db) {
  const int64_t outf = g.size(-1);
  const int64_t rows = shape_numel(Shape(g.shape().begin(), g.shape().end() - 1));
  const Tensor<T> gc = g.contiguous();
  if (dx) {
    FOREDIFF_CHECK(W.defined(), "linear_backward: the input gradient needs the weight");
    const int64_t in = W.size(1);
    const Tensor<T> Wc = W.contiguous();
    Shape xs = g.shape();
    xs.back() = in;
    *dx = Tensor<T>::uninitialized(xs);  // beta = 0 overwrites
    detail::gemm_fast<T>(false, false, rows, in, outf, gc.data(), outf, Wc.data(), in, T(0), dx->data(), in);
  }
  if (dW) {
    FOREDIFF_CHECK(x.defined(), "linear_backward: the weight gradient needs the input");
    const int64_t in = x.size(-1);
    const Tensor<T> xc = x.contiguous();
    *dW = Tensor<T>::uninitialized({outf, in});  // beta = 0 overwrites
    detail::gemm_fast<T>(true, false, outf, in, rows, gc.data(), outf, xc.data(), in, T(0), dW->data(), in);
  }
  if (db) {
    *db = Tensor<T>({outf});
    detail::column_sums(gc.data(), rows, outf, outf, db->data(), false);
  }
}

}  // namespace forediff
