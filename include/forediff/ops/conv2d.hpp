// 2-D convolution on plain tensors: conv2d (torch.nn.functional.conv2d's layouts and output-size rule,
// dilation 1, groups 1) with its backward pass, built like conv1d on im2col / col2im and a GEMM (float on
// the AVX-512 panel kernels where the CPU has them, ops/panel_gemm.hpp; else the tiled Eigen GEMM).
// Batches are processed in fixed blocks laid side by side as GEMM columns, so the blocking depends on the
// shapes only and results do not depend on the thread count.
#pragma once

#include <algorithm>
#include <cstring>

#include "forediff/core/aligned_buffer.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/ops/conv.hpp"
#include "forediff/ops/linear.hpp"
#include "forediff/ops/panel_gemm.hpp"

namespace forediff {

// Hyper-parameters of a 2-D convolution (height, width): what ResNets use. Dilation and groups are 1.
struct Conv2dOptions {
  int64_t stride_h = 1, stride_w = 1;
  int64_t padding_h = 0, padding_w = 0;
  static Conv2dOptions square(int64_t stride, int64_t padding) { return {stride, stride, padding, padding}; }
};

// Output size of conv2d along one axis: floor((L + 2p - K) / s) + 1 (0 for a too-short input).
inline int64_t conv2d_output_size(int64_t L, int64_t K, int64_t stride, int64_t padding) {
  const int64_t span = L + 2 * padding - K;
  return span < 0 ? 0 : span / stride + 1;
}

namespace detail {

// The geometry of one 2-D convolution: rows and columns are each a 1-D ConvGeometry.
struct Conv2dGeometry {
  ConvGeometry h, w;
  int64_t out_plane() const { return h.cols * w.cols; }
  int64_t in_plane() const { return h.len * w.len; }
  int64_t taps() const { return h.K * w.K; }
};

inline Conv2dGeometry conv2d_geometry(int64_t H, int64_t W, int64_t KH, int64_t KW, const Conv2dOptions& o) {
  return {{H, conv2d_output_size(H, KH, o.stride_h, o.padding_h), KH, o.stride_h, o.padding_h, 1},
          {W, conv2d_output_size(W, KW, o.stride_w, o.padding_w), KW, o.stride_w, o.padding_w, 1}};
}

// col[(c * KH + kh) * KW + kw, j * Ho * Wo + oh * Wo + ow] = src[b0 + j, c, oh * sh - ph + kh, ow * sw - pw +
// kw] (0 outside), for the nb batches starting at b0. src is contiguous [B, C, H, W].
template <class T>
void im2col2d(const T* src, int64_t C, int64_t b0, int64_t nb, const Conv2dGeometry& g, T* col) {
  const int64_t P = g.out_plane(), ld = nb * P, Wo = g.w.cols, Ho = g.h.cols;
  parallel_for_each(C * g.taps(), 16, [&](int64_t r) {
    const int64_t c = r / g.taps(), kh = (r / g.w.K) % g.h.K, kw = r % g.w.K;
    int64_t h_lo, h_hi, w_lo, w_hi;
    g.h.valid_range(kh, &h_lo, &h_hi);
    g.w.valid_range(kw, &w_lo, &w_hi);
    for (int64_t j = 0; j < nb; ++j) {
      T* dst = col + r * ld + j * P;
      const T* plane = src + ((b0 + j) * C + c) * g.in_plane();
      std::fill(dst, dst + h_lo * Wo, T(0));
      for (int64_t oh = h_lo; oh < h_hi; ++oh) {
        T* d = dst + oh * Wo;
        const T* s = plane + (oh * g.h.stride - g.h.padding + kh) * g.w.len + kw - g.w.padding;
        std::fill(d, d + w_lo, T(0));
        if (g.w.stride == 1) {
          std::memcpy(d + w_lo, s + w_lo, static_cast<size_t>(w_hi - w_lo) * sizeof(T));
        } else {
          for (int64_t ow = w_lo; ow < w_hi; ++ow) d[ow] = s[ow * g.w.stride];
        }
        std::fill(d + w_hi, d + Wo, T(0));
      }
      std::fill(dst + h_hi * Wo, dst + Ho * Wo, T(0));
    }
  }, static_cast<double>(nb * C * g.taps()) * static_cast<double>(P));
}

// The adjoint of im2col2d: dst[b0 + j, c, position] += col[tap row, column]. Each (batch, channel) plane
// of dst is written by one task, taps in order, so the sum order is fixed.
template <class T>
void col2im2d(const T* col, int64_t C, int64_t b0, int64_t nb, const Conv2dGeometry& g, T* dst) {
  const int64_t P = g.out_plane(), ld = nb * P, Wo = g.w.cols;
  parallel_for_each(nb * C, 4, [&](int64_t i) {
    const int64_t j = i / C, c = i % C;
    T* plane = dst + ((b0 + j) * C + c) * g.in_plane();
    for (int64_t kh = 0; kh < g.h.K; ++kh) {
      int64_t h_lo, h_hi;
      g.h.valid_range(kh, &h_lo, &h_hi);
      for (int64_t kw = 0; kw < g.w.K; ++kw) {
        int64_t w_lo, w_hi;
        g.w.valid_range(kw, &w_lo, &w_hi);
        const T* s = col + ((c * g.h.K + kh) * g.w.K + kw) * ld + j * P;
        for (int64_t oh = h_lo; oh < h_hi; ++oh) {
          T* d = plane + (oh * g.h.stride - g.h.padding + kh) * g.w.len + kw - g.w.padding;
          const T* so = s + oh * Wo;
          if (g.w.stride == 1) {
            for (int64_t ow = w_lo; ow < w_hi; ++ow) d[ow] += so[ow];
          } else {
            for (int64_t ow = w_lo; ow < w_hi; ++ow) d[ow * g.w.stride] += so[ow];
          }
        }
      }
    }
  }, static_cast<double>(nb * C * g.taps()) * static_cast<double>(P));
}

// A 1x1 kernel at stride 1 without padding needs no im2col: the columns are the input planes.
inline bool is_pointwise(const Conv2dGeometry& g) {
  return g.taps() == 1 && g.h.stride == 1 && g.w.stride == 1 && g.h.padding == 0 && g.w.padding == 0;
}

}  // namespace detail

// Checks conv2d's operands: x [B, Cin, H, W], W [Cout, Cin, KH, KW], b [Cout] or undefined. Returns the
// geometry (output Ho x Wo in its cols).
template <class T>
detail::Conv2dGeometry check_conv2d_args(const Tensor<T>& x, const Tensor<T>& W, const Tensor<T>& b,
                                         const Conv2dOptions& o) {
  const char* op = "conv2d";
  FOREDIFF_CHECK(o.stride_h > 0 && o.stride_w > 0, op, ": strides must be positive, got ", o.stride_h, " x ",
                 o.stride_w);
  FOREDIFF_CHECK(o.padding_h >= 0 && o.padding_w >= 0, op, ": padding must be non-negative, got ",
                 o.padding_h, " x ", o.padding_w);
  FOREDIFF_CHECK(x.defined() && W.defined(), op, ": input and weight must be defined");
  FOREDIFF_CHECK(x.dim() == 4, op, ": input must be [batch, channels, height, width], got ",
                 to_string(x.shape()));
  FOREDIFF_CHECK(W.dim() == 4, op, ": weight must be [out_channels, in_channels, kernel_h, kernel_w], got ",
                 to_string(W.shape()));
  FOREDIFF_CHECK(W.size(1) == x.size(1), op, ": weight ", to_string(W.shape()), " expects ", W.size(1),
                 " input channels, but input ", to_string(x.shape()), " has ", x.size(1));
  FOREDIFF_CHECK(W.size(2) > 0 && W.size(3) > 0, op, ": kernel size must be positive, weight ",
                 to_string(W.shape()));
  if (b.defined())
    FOREDIFF_CHECK(b.dim() == 1 && b.size(0) == W.size(0), op, ": bias must be [", W.size(0), "], got ",
                   to_string(b.shape()));
  FOREDIFF_CHECK(x.size(2) + 2 * o.padding_h >= W.size(2) && x.size(3) + 2 * o.padding_w >= W.size(3), op,
                 ": input ", to_string(x.shape()), " padded by ", o.padding_h, " x ", o.padding_w,
                 " is smaller than the kernel ", W.size(2), " x ", W.size(3));
  return detail::conv2d_geometry(x.size(2), x.size(3), W.size(2), W.size(3), o);
}

// conv2d as torch.nn.functional.conv2d (dilation 1, groups 1): x [B, Cin, H, W], W [Cout, Cin, KH, KW],
// b [Cout] or undefined. Returns [B, Cout, Ho, Wo], contiguous.
template <class T>
Tensor<T> conv2d(const Tensor<T>& x, const Tensor<T>& W, const Tensor<T>& b = Tensor<T>(),
                 const Conv2dOptions& o = {}) {
  const detail::Conv2dGeometry geo = check_conv2d_args(x, W, b, o);
  const int64_t B = x.size(0), Cin = x.size(1), Cout = W.size(0), R = Cin * geo.taps(), P = geo.out_plane();
  const Tensor<T> xc = x.contiguous(), Wc = W.contiguous();
  const Tensor<T> bc = b.defined() ? b.contiguous() : Tensor<T>();
  Tensor<T> out = Tensor<T>::uninitialized({B, Cout, geo.h.cols, geo.w.cols});  // every value is written below
  if (B == 0 || Cout == 0 || P == 0) return out;
  const int64_t nbmax = detail::conv_batch_block(B, R * P);
  T* col = detail::kernel_scratch<T>(detail::kScratchConvColumns, R * nbmax * P);
  T* res = detail::kernel_scratch<T>(detail::kScratchConvResult, Cout * nbmax * P);
  for (int64_t b0 = 0; b0 < B; b0 += nbmax) {
    const int64_t nb = std::min(nbmax, B - b0), N = nb * P;
    if (detail::is_pointwise(geo))
      detail::batch_to_columns(xc.data(), Cin, P, b0, nb, col);
    else
      detail::im2col2d(xc.data(), Cin, b0, nb, geo, col);
    detail::gemm_fast<T>(false, false, Cout, N, R, Wc.data(), R, col, N, T(0), res, N);
    detail::columns_to_batch(res, Cout, P, b0, nb, bc.defined() ? bc.data() : nullptr, out.data());
  }
  return out;
}

// Gradients of conv2d for the cotangent g [B, Cout, Ho, Wo]; null outputs are skipped. dx gets x_shape,
// dW W_shape, db [Cout]. As for conv1d_backward, x is read only for dW and W only for dx.
template <class T>
void conv2d_backward(const Tensor<T>& g, const Tensor<T>& x, const Tensor<T>& W, const Shape& x_shape,
                     const Shape& W_shape, const Conv2dOptions& o, Tensor<T>* dx, Tensor<T>* dW,
                     Tensor<T>* db) {
  const detail::Conv2dGeometry geo =
      detail::conv2d_geometry(x_shape[2], x_shape[3], W_shape[2], W_shape[3], o);
  const int64_t B = x_shape[0], Cin = x_shape[1], Cout = W_shape[0], R = Cin * geo.taps(),
                P = geo.out_plane();
  const Tensor<T> gc = g.contiguous();
  if (db) *db = detail::conv_bias_grad(gc.reshape({B, Cout, P}));
  if (!dx && !dW) return;
  const Tensor<T> xc = dW ? x.contiguous() : Tensor<T>();
  const Tensor<T> Wc = dx ? W.contiguous() : Tensor<T>();
  if (dx) *dx = Tensor<T>(x_shape);
  if (dW) *dW = Tensor<T>(W_shape);
  if (B == 0 || P == 0) return;
  const bool pointwise = detail::is_pointwise(geo);
  const int64_t nbmax = detail::conv_batch_block(B, R * P);
  T* col = detail::kernel_scratch<T>(detail::kScratchConvColumns, R * nbmax * P);
  T* gcol = detail::kernel_scratch<T>(detail::kScratchConvResult, Cout * nbmax * P);
  for (int64_t b0 = 0; b0 < B; b0 += nbmax) {
    const int64_t nb = std::min(nbmax, B - b0), N = nb * P;
    detail::batch_to_columns(gc.data(), Cout, P, b0, nb, gcol);
    if (dW) {
      // dW += G [Cout, N] col^T; batch blocks are added in order (beta = 1 after the first).
      if (pointwise)
        detail::batch_to_columns(xc.data(), Cin, P, b0, nb, col);
      else
        detail::im2col2d(xc.data(), Cin, b0, nb, geo, col);
      detail::gemm_fast<T>(false, true, Cout, R, N, gcol, N, col, N, b0 == 0 ? T(0) : T(1),
                           dW->data(), R);
    }
    if (dx) {
      // dcol = W^T G, scattered back onto the input positions.
      detail::gemm_fast<T>(true, false, R, N, Cout, Wc.data(), R, gcol, N, T(0), col, N);
      if (pointwise)
        detail::columns_to_batch<T>(col, Cin, P, b0, nb, nullptr, dx->data());
      else
        detail::col2im2d(col, Cin, b0, nb, geo, dx->data());
    }
  }
}

}  // namespace forediff
