// 1-D convolution kernels on plain tensors: conv1d and conv_transpose1d (PyTorch's layouts and
// output-length rules) with their backward passes, built on im2col / col2im and gemm_fast
// (ops/panel_gemm.hpp: float on the AVX-512 panel kernel where the CPU has it, else the tiled Eigen
// GEMM). Batches are processed in fixed blocks laid side by side as GEMM columns, so short sequences
// still give big GEMMs.
#pragma once

#include <algorithm>
#include <cstring>
#include <memory>
#include <vector>

#include "forediff/core/tensor.hpp"
#include "forediff/ops/gemm.hpp"
#include "forediff/ops/linear.hpp"
#include "forediff/ops/panel_gemm.hpp"

namespace forediff {

// Hyper-parameters of a 1-D convolution, as in torch.nn.functional.conv1d / conv_transpose1d.
struct Conv1dOptions {
  int64_t stride = 1;
  int64_t padding = 0;
  int64_t dilation = 1;
  int64_t groups = 1;
  int64_t output_padding = 0;  // conv_transpose1d only
};

namespace detail {

// Column buffers hold at most about this many elements; the batch block size follows from it (and
// from the shapes only, never from the thread count).
inline constexpr int64_t kConvColumnBudget = int64_t(1) << 22;

// An uninitialised work buffer (every element is written before it is read).
template <class T>
std::unique_ptr<T[]> scratch(int64_t n) {
  return std::unique_ptr<T[]>(new T[static_cast<size_t>(std::max<int64_t>(1, n))]);
}

inline int64_t conv_batch_block(int64_t batch, int64_t per_batch) {
  return std::max<int64_t>(1, std::min<int64_t>(batch, kConvColumnBudget / std::max<int64_t>(1, per_batch)));
}

// The geometry shared by im2col and col2im: a signal of length `len` per channel, read at positions
// t * stride - padding + k * dilation for t in [0, cols), k in [0, K).
struct ConvGeometry {
  int64_t len, cols, K, stride, padding, dilation;
  // The range of t whose position for tap k lies inside [0, len).
  void valid_range(int64_t k, int64_t* t_lo, int64_t* t_hi) const {
    const int64_t shift = k * dilation - padding;  // position = t * stride + shift
    int64_t lo = shift >= 0 ? 0 : (-shift + stride - 1) / stride;
    int64_t hi = len - 1 - shift < 0 ? 0 : (len - 1 - shift) / stride + 1;
    *t_lo = std::min(lo, cols);
    *t_hi = std::max(*t_lo, std::min(hi, cols));
  }
};

// col[(c * K + k), j * cols + t] = src[b0 + j, c, t * stride - padding + k * dilation] (0 outside),
// for the nb batches starting at b0, the C channels starting at c0. src is contiguous [B, Ctot, len];
// col is [C * K, nb * cols] row-major.
template <class T>
void im2col(const T* src, int64_t Ctot, int64_t c0, int64_t C, int64_t b0, int64_t nb, const ConvGeometry& g, T* col) {
  const int64_t ld = nb * g.cols;
  parallel_for_chunks(C * g.K, 64, [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      const int64_t c = r / g.K, k = r % g.K;
      int64_t t_lo, t_hi;
      g.valid_range(k, &t_lo, &t_hi);
      const int64_t shift = k * g.dilation - g.padding;
      for (int64_t j = 0; j < nb; ++j) {
        T* dst = col + r * ld + j * g.cols;
        const T* s = src + ((b0 + j) * Ctot + c0 + c) * g.len + shift;
        std::fill(dst, dst + t_lo, T(0));
        if (g.stride == 1) {
          std::memcpy(dst + t_lo, s + t_lo, static_cast<size_t>(t_hi - t_lo) * sizeof(T));
        } else {
          for (int64_t t = t_lo; t < t_hi; ++t) dst[t] = s[t * g.stride];
        }
        std::fill(dst + t_hi, dst + g.cols, T(0));
      }
    }
  }, static_cast<double>(nb * C * g.K) * static_cast<double>(g.cols));
}

// The adjoint of im2col: dst[b0 + j, c0 + c, position(t, k)] += col[(c * K + k), j * cols + t].
// Each (batch, channel) row of dst is written by one task, taps in order, so the sum order is fixed.
template <class T>
void col2im(const T* col, int64_t Ctot, int64_t c0, int64_t C, int64_t b0, int64_t nb, const ConvGeometry& g, T* dst) {
  const int64_t ld = nb * g.cols;
  parallel_for_chunks(nb * C, 16, [&](int64_t i0, int64_t i1) {
    for (int64_t i = i0; i < i1; ++i) {
      const int64_t j = i / C, c = i % C;
      T* d = dst + ((b0 + j) * Ctot + c0 + c) * g.len;
      for (int64_t k = 0; k < g.K; ++k) {
        int64_t t_lo, t_hi;
        g.valid_range(k, &t_lo, &t_hi);
        const T* s = col + (c * g.K + k) * ld + j * g.cols;
        T* dk = d + k * g.dilation - g.padding;
        if (g.stride == 1) {
          for (int64_t t = t_lo; t < t_hi; ++t) dk[t] += s[t];
        } else {
          for (int64_t t = t_lo; t < t_hi; ++t) dk[t * g.stride] += s[t];
        }
      }
    }
  }, static_cast<double>(nb * C * g.K) * static_cast<double>(g.cols));
}

// Copies rows [b0, b0+nb) of a contiguous [B, C, L] tensor into a [C, nb * L] matrix (channels as
// GEMM rows, batch-major columns), and back.
template <class T>
void batch_to_columns(const T* src, int64_t C, int64_t L, int64_t b0, int64_t nb, T* dst) {
  parallel_for_chunks(C, 64, [&](int64_t c0, int64_t c1) {
    for (int64_t c = c0; c < c1; ++c)
      for (int64_t j = 0; j < nb; ++j)
        std::memcpy(dst + c * nb * L + j * L, src + ((b0 + j) * C + c) * L, static_cast<size_t>(L) * sizeof(T));
  }, static_cast<double>(nb) * static_cast<double>(C) * static_cast<double>(L));
}
// dst[b0 + j, c, :] = src[c, j * L ...] (+ bias[c] when given).
template <class T>
void columns_to_batch(const T* src, int64_t C, int64_t L, int64_t b0, int64_t nb, const T* bias, T* dst) {
  parallel_for_chunks(nb * C, 64, [&](int64_t i0, int64_t i1) {
    for (int64_t i = i0; i < i1; ++i) {
      const int64_t j = i / C, c = i % C;
      const T* s = src + c * nb * L + j * L;
      T* d = dst + ((b0 + j) * C + c) * L;
      if (bias) {
        const T bc = bias[c];
        for (int64_t t = 0; t < L; ++t) d[t] = s[t] + bc;
      } else {
        std::memcpy(d, s, static_cast<size_t>(L) * sizeof(T));
      }
    }
  }, static_cast<double>(nb) * static_cast<double>(C) * static_cast<double>(L));
}

// Bias gradient of a [B, C, L] cotangent: db[c] = sum over b, t, in (b, t) order, double for float.
template <class T>
Tensor<T> conv_bias_grad(const Tensor<T>& g) {
  using A = accumulate_t<T>;
  const int64_t B = g.size(0), C = g.size(1), L = g.size(2);
  Tensor<T> db({C});
  const T* gp = g.data();
  T* out = db.data();
  parallel_for_chunks(C, 16, [&](int64_t c0, int64_t c1) {
    for (int64_t c = c0; c < c1; ++c) {
      A s = 0;
      for (int64_t b = 0; b < B; ++b) {
        const T* row = gp + (b * C + c) * L;
        for (int64_t t = 0; t < L; ++t) s += static_cast<A>(row[t]);
      }
      out[c] = static_cast<T>(s);
    }
  }, static_cast<double>(B) * static_cast<double>(C) * static_cast<double>(L));
  return db;
}

inline void check_conv_options(const Conv1dOptions& o, const char* op) {
  FOREDIFF_CHECK(o.stride > 0, op, ": stride must be positive, got ", o.stride);
  FOREDIFF_CHECK(o.dilation > 0, op, ": dilation must be positive, got ", o.dilation);
  FOREDIFF_CHECK(o.padding >= 0, op, ": padding must be non-negative, got ", o.padding);
  FOREDIFF_CHECK(o.groups > 0, op, ": groups must be positive, got ", o.groups);
}

}  // namespace detail

// Output length of conv1d: floor((L + 2p - d(K-1) - 1) / s) + 1 (may be <= 0 for a too-short input).
inline int64_t conv1d_output_length(int64_t L, int64_t K, const Conv1dOptions& o) {
  const int64_t span = L + 2 * o.padding - o.dilation * (K - 1) - 1;
  return span < 0 ? 0 : span / o.stride + 1;
}
// Output length of conv_transpose1d: (L-1)s - 2p + d(K-1) + output_padding + 1.
inline int64_t conv_transpose1d_output_length(int64_t L, int64_t K, const Conv1dOptions& o) {
  return (L - 1) * o.stride - 2 * o.padding + o.dilation * (K - 1) + o.output_padding + 1;
}

// Checks conv1d's operands: x [B, Cin, L], W [Cout, Cin/groups, K], b [Cout] or undefined. Returns Lout.
template <class T>
int64_t check_conv1d_args(const Tensor<T>& x, const Tensor<T>& W, const Tensor<T>& b, const Conv1dOptions& o) {
  const char* op = "conv1d";
  detail::check_conv_options(o, op);
  FOREDIFF_CHECK(x.defined() && W.defined(), op, ": input and weight must be defined");
  FOREDIFF_CHECK(x.dim() == 3, op, ": input must be [batch, channels, length], got ", to_string(x.shape()));
  FOREDIFF_CHECK(W.dim() == 3, op, ": weight must be [out_channels, in_channels/groups, kernel], got ",
                 to_string(W.shape()));
  const int64_t Cin = x.size(1), Cout = W.size(0), K = W.size(2);
  FOREDIFF_CHECK(Cin % o.groups == 0, op, ": groups ", o.groups, " does not divide the input's ", Cin,
                 " channels (input ", to_string(x.shape()), ")");
  FOREDIFF_CHECK(Cout % o.groups == 0, op, ": groups ", o.groups, " does not divide the weight's ", Cout,
                 " output channels (weight ", to_string(W.shape()), ")");
  FOREDIFF_CHECK(W.size(1) * o.groups == Cin, op, ": weight ", to_string(W.shape()), " with groups ", o.groups,
                 " expects ", W.size(1) * o.groups, " input channels, but input ", to_string(x.shape()), " has ", Cin);
  FOREDIFF_CHECK(K > 0, op, ": kernel size must be positive, weight ", to_string(W.shape()));
  if (b.defined())
    FOREDIFF_CHECK(b.dim() == 1 && b.size(0) == Cout, op, ": bias must be [", Cout, "], got ", to_string(b.shape()));
  const int64_t padded = x.size(2) + 2 * o.padding, span = o.dilation * (K - 1) + 1;
  FOREDIFF_CHECK(padded >= span, op, ": input ", to_string(x.shape()), " padded to length ", padded,
                 " is shorter than the dilated kernel span ", span, " (kernel ", K, ", dilation ", o.dilation,
                 "): the output length would be non-positive");
  return conv1d_output_length(x.size(2), K, o);
}

// conv1d as torch.nn.functional.conv1d: x [B, Cin, L], W [Cout, Cin/groups, K], b [Cout] or undefined.
// Returns [B, Cout, Lout], contiguous.
template <class T>
Tensor<T> conv1d(const Tensor<T>& x, const Tensor<T>& W, const Tensor<T>& b = Tensor<T>(),
                 const Conv1dOptions& o = {}) {
  const int64_t Lout = check_conv1d_args(x, W, b, o);
  const int64_t B = x.size(0), Cin = x.size(1), L = x.size(2), Cout = W.size(0), K = W.size(2);
  const int64_t G = o.groups, Cg = Cin / G, Og = Cout / G;
  const Tensor<T> xc = x.contiguous(), Wc = W.contiguous();
  const Tensor<T> bc = b.defined() ? b.contiguous() : Tensor<T>();
  Tensor<T> out({B, Cout, Lout});
  if (B == 0 || Cout == 0 || Lout == 0) return out;
  const detail::ConvGeometry geo{L, Lout, K, o.stride, o.padding, o.dilation};
  const int64_t nbmax = detail::conv_batch_block(B, Cin * K * Lout);
  const auto col = detail::scratch<T>(Cin * K * nbmax * Lout), res = detail::scratch<T>(Cout * nbmax * Lout);
  for (int64_t b0 = 0; b0 < B; b0 += nbmax) {
    const int64_t nb = std::min(nbmax, B - b0), N = nb * Lout;
    detail::im2col(xc.data(), Cin, 0, Cin, b0, nb, geo, col.get());
    for (int64_t g = 0; g < G; ++g)
      detail::gemm_fast<T>(false, false, Og, N, Cg * K, Wc.data() + g * Og * Cg * K, Cg * K,
                            col.get() + g * Cg * K * N, N, T(0), res.get() + g * Og * N, N);
    detail::columns_to_batch(res.get(), Cout, Lout, b0, nb, bc.defined() ? bc.data() : nullptr, out.data());
  }
  return out;
}

// Gradients of conv1d for the cotangent g [B, Cout, Lout]; null outputs are skipped. dx gets x_shape,
// dW W_shape, db [Cout]; results are new contiguous tensors. Only the data the requested gradients need
// is read (x for dW, W for dx); the other tensor may be undefined.
template <class T>
void conv1d_backward(const Tensor<T>& g, const Tensor<T>& x, const Tensor<T>& W, const Shape& x_shape,
                     const Shape& W_shape, const Conv1dOptions& o, Tensor<T>* dx, Tensor<T>* dW, Tensor<T>* db) {
  const int64_t B = x_shape[0], Cin = x_shape[1], L = x_shape[2], Cout = W_shape[0], K = W_shape[2];
  const int64_t Lout = g.size(2), G = o.groups, Cg = Cin / G, Og = Cout / G;
  const Tensor<T> gc = g.contiguous();
  if (db) *db = detail::conv_bias_grad(gc);
  if (!dx && !dW) return;
  const Tensor<T> xc = dW ? x.contiguous() : Tensor<T>();
  const Tensor<T> Wc = dx ? W.contiguous() : Tensor<T>();
  if (dx) *dx = Tensor<T>({B, Cin, L});
  if (dW) *dW = Tensor<T>(W_shape);
  const detail::ConvGeometry geo{L, Lout, K, o.stride, o.padding, o.dilation};
  const int64_t nbmax = detail::conv_batch_block(B, Cin * K * Lout);
  const auto col = detail::scratch<T>(Cin * K * nbmax * Lout), gcol = detail::scratch<T>(Cout * nbmax * Lout);
  for (int64_t b0 = 0; b0 < B; b0 += nbmax) {
    const int64_t nb = std::min(nbmax, B - b0), N = nb * Lout;
    detail::batch_to_columns(gc.data(), Cout, Lout, b0, nb, gcol.get());
    if (dW) {
      // dW_g += G_g [Og, N] col_g^T; batch blocks are added in order (beta = 1 after the first).
      detail::im2col(xc.data(), Cin, 0, Cin, b0, nb, geo, col.get());
      for (int64_t g = 0; g < G; ++g)
        detail::gemm_fast<T>(false, true, Og, Cg * K, N, gcol.get() + g * Og * N, N,
                             col.get() + g * Cg * K * N, N, b0 == 0 ? T(0) : T(1), dW->data() + g * Og * Cg * K,
                             Cg * K);
    }
    if (dx) {
      // dcol_g = W_g^T G_g, scattered back onto the input positions.
      for (int64_t g = 0; g < G; ++g)
        detail::gemm_fast<T>(true, false, Cg * K, N, Og, Wc.data() + g * Og * Cg * K, Cg * K,
                             gcol.get() + g * Og * N, N, T(0), col.get() + g * Cg * K * N, N);
      detail::col2im(col.get(), Cin, 0, Cin, b0, nb, geo, dx->data());
    }
  }
}

// Checks conv_transpose1d's operands: x [B, Cin, L], W [Cin, Cout/groups, K], b [Cout] or undefined.
// Returns Lout.
template <class T>
int64_t check_conv_transpose1d_args(const Tensor<T>& x, const Tensor<T>& W, const Tensor<T>& b,
                                    const Conv1dOptions& o) {
  const char* op = "conv_transpose1d";
  detail::check_conv_options(o, op);
  FOREDIFF_CHECK(x.defined() && W.defined(), op, ": input and weight must be defined");
  FOREDIFF_CHECK(x.dim() == 3, op, ": input must be [batch, channels, length], got ", to_string(x.shape()));
  FOREDIFF_CHECK(W.dim() == 3, op, ": weight must be [in_channels, out_channels/groups, kernel], got ",
                 to_string(W.shape()));
  const int64_t Cin = x.size(1), K = W.size(2);
  FOREDIFF_CHECK(W.size(0) == Cin, op, ": weight ", to_string(W.shape()), " expects ", W.size(0),
                 " input channels, but input ", to_string(x.shape()), " has ", Cin);
  FOREDIFF_CHECK(Cin % o.groups == 0, op, ": groups ", o.groups, " does not divide the input's ", Cin,
                 " channels (input ", to_string(x.shape()), ")");
  FOREDIFF_CHECK(K > 0, op, ": kernel size must be positive, weight ", to_string(W.shape()));
  FOREDIFF_CHECK(o.output_padding >= 0 && (o.output_padding < o.stride || o.output_padding < o.dilation), op,
                 ": output_padding ", o.output_padding, " must be smaller than stride ", o.stride, " or dilation ",
                 o.dilation);
  const int64_t Cout = W.size(1) * o.groups;
  if (b.defined())
    FOREDIFF_CHECK(b.dim() == 1 && b.size(0) == Cout, op, ": bias must be [", Cout, "], got ", to_string(b.shape()));
  const int64_t Lout = conv_transpose1d_output_length(x.size(2), K, o);
  FOREDIFF_CHECK(Lout > 0, op, ": input ", to_string(x.shape()), " with kernel ", K, ", stride ", o.stride,
                 ", padding ", o.padding, " gives a non-positive output length ", Lout);
  return Lout;
}

// conv_transpose1d as torch.nn.functional.conv_transpose1d: x [B, Cin, L], W [Cin, Cout/groups, K],
// b [Cout] or undefined. Returns [B, Cout, Lout]. It is the adjoint of conv1d: a GEMM W^T x, then col2im.
template <class T>
Tensor<T> conv_transpose1d(const Tensor<T>& x, const Tensor<T>& W, const Tensor<T>& b = Tensor<T>(),
                           const Conv1dOptions& o = {}) {
  const int64_t Lout = check_conv_transpose1d_args(x, W, b, o);
  const int64_t B = x.size(0), Cin = x.size(1), L = x.size(2), K = W.size(2);
  const int64_t G = o.groups, Cg = Cin / G, Og = W.size(1), Cout = Og * G;
  const Tensor<T> xc = x.contiguous(), Wc = W.contiguous();
  Tensor<T> out({B, Cout, Lout});
  if (B == 0 || Cout == 0) return out;
  // The conv that this op transposes reads `out` (length Lout) and produces L columns.
  const detail::ConvGeometry geo{Lout, L, K, o.stride, o.padding, o.dilation};
  const int64_t nbmax = detail::conv_batch_block(B, std::max(Cout * K, Cin) * L);
  const auto xcol = detail::scratch<T>(Cin * nbmax * L), col = detail::scratch<T>(Cout * K * nbmax * L);
  for (int64_t b0 = 0; b0 < B; b0 += nbmax) {
    const int64_t nb = std::min(nbmax, B - b0), N = nb * L;
    detail::batch_to_columns(xc.data(), Cin, L, b0, nb, xcol.get());
    // col_g [Og*K, N] = W_g^T, with W_g stored [Cg, Og*K].
    for (int64_t g = 0; g < G; ++g)
      detail::gemm_fast<T>(true, false, Og * K, N, Cg, Wc.data() + g * Cg * Og * K, Og * K,
                            xcol.get() + g * Cg * N, N, T(0), col.get() + g * Og * K * N, N);
    detail::col2im(col.get(), Cout, 0, Cout, b0, nb, geo, out.data());
  }
  if (b.defined()) {
    const Tensor<T> bc = b.contiguous();
    const T* bp = bc.data();
    T* y = out.data();
    parallel_for_chunks(B * Cout, 64, [&](int64_t i0, int64_t i1) {
      for (int64_t i = i0; i < i1; ++i) {
        const T bv = bp[i % Cout];
        for (int64_t t = 0; t < Lout; ++t) y[i * Lout + t] += bv;
      }
    }, static_cast<double>(B) * static_cast<double>(Cout) * static_cast<double>(Lout));
  }
  return out;
}

// Gradients of conv_transpose1d for the cotangent g [B, Cout, Lout]: dx = conv1d(g, W) (an im2col of
// g and a GEMM), dW_g += x_g col_g^T, db = sums of g. Null outputs are skipped; as for conv1d_backward,
// x is read only for dW and W only for dx.
template <class T>
void conv_transpose1d_backward(const Tensor<T>& g, const Tensor<T>& x, const Tensor<T>& W, const Shape& x_shape,
                               const Shape& W_shape, const Conv1dOptions& o, Tensor<T>* dx, Tensor<T>* dW,
                               Tensor<T>* db) {
  const int64_t B = x_shape[0], Cin = x_shape[1], L = x_shape[2], K = W_shape[2];
  const int64_t G = o.groups, Cg = Cin / G, Og = W_shape[1], Cout = Og * G, Lout = g.size(2);
  const Tensor<T> gc = g.contiguous();
  if (db) *db = detail::conv_bias_grad(gc);
  if (!dx && !dW) return;
  const Tensor<T> xc = dW ? x.contiguous() : Tensor<T>();
  const Tensor<T> Wc = dx ? W.contiguous() : Tensor<T>();
  if (dx) *dx = Tensor<T>({B, Cin, L});
  if (dW) *dW = Tensor<T>(W_shape);
  const detail::ConvGeometry geo{Lout, L, K, o.stride, o.padding, o.dilation};
  const int64_t nbmax = detail::conv_batch_block(B, std::max(Cout * K, Cin) * L);
  const auto xcol = detail::scratch<T>(Cin * nbmax * L), col = detail::scratch<T>(Cout * K * nbmax * L);
  for (int64_t b0 = 0; b0 < B; b0 += nbmax) {
    const int64_t nb = std::min(nbmax, B - b0), N = nb * L;
    detail::im2col(gc.data(), Cout, 0, Cout, b0, nb, geo, col.get());
    if (dx) {
      // dx_g [Cg, N] = W_g [Cg, Og*K] col_g.
      for (int64_t g = 0; g < G; ++g)
        detail::gemm_fast<T>(false, false, Cg, N, Og * K, Wc.data() + g * Cg * Og * K, Og * K,
                             col.get() + g * Og * K * N, N, T(0), xcol.get() + g * Cg * N, N);
      detail::columns_to_batch<T>(xcol.get(), Cin, L, b0, nb, nullptr, dx->data());
    }
    if (dW) {
      detail::batch_to_columns(xc.data(), Cin, L, b0, nb, xcol.get());
      for (int64_t g = 0; g < G; ++g)
        detail::gemm_fast<T>(false, true, Cg, Og * K, N, xcol.get() + g * Cg * N, N,
                             col.get() + g * Og * K * N, N, b0 == 0 ? T(0) : T(1), dW->data() + g * Cg * Og * K,
                             Og * K);
    }
  }
}

}  // namespace forediff
