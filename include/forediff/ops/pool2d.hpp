// 2-D pooling on plain tensors [B, C, H, W]: max_pool2d (torch's floor output-size rule, implicit -inf
// padding) and adaptive_avg_pool2d (torch's bins: start floor(i * L / n), end ceil((i + 1) * L / n)), with
// their backward passes. Each (batch, channel) plane is one task, so results do not depend on the thread
// count.
#pragma once

#include <algorithm>
#include <cmath>
#include <limits>

#include "forediff/core/tensor.hpp"
#include "forediff/ops/image_planes.hpp"
#include "forediff/ops/reduce.hpp"

namespace forediff {

struct MaxPool2dOptions {
  int64_t kernel_h = 1, kernel_w = 1;
  int64_t stride_h = 1, stride_w = 1;
  int64_t padding_h = 0, padding_w = 0;
  static MaxPool2dOptions square(int64_t kernel, int64_t stride, int64_t padding) {
    return {kernel, kernel, stride, stride, padding, padding};
  }
};

// Output size of max_pool2d along one axis: floor((L + 2p - K) / s) + 1.
inline int64_t max_pool2d_output_size(int64_t L, int64_t K, int64_t stride, int64_t padding) {
  return (L + 2 * padding - K) / stride + 1;
}

// The result of max_pool2d: values and, per output element, the flat index (h * W + w) in its input
// plane that the backward sends the gradient to.
template <class T>
struct MaxPool2dResult {
  Tensor<T> values;
  Tensor<int64_t> indices;
};

template <class T>
void check_max_pool2d_args(const Tensor<T>& x, const MaxPool2dOptions& o) {
  const char* op = "max_pool2d";
  detail::check_image_batch(x, op);
  FOREDIFF_CHECK(o.kernel_h > 0 && o.kernel_w > 0 && o.stride_h > 0 && o.stride_w > 0, op,
                 ": kernel and stride must be positive, got kernel ", o.kernel_h, " x ", o.kernel_w, ", stride ",
                 o.stride_h, " x ", o.stride_w);
  FOREDIFF_CHECK(o.padding_h >= 0 && o.padding_w >= 0 && 2 * o.padding_h <= o.kernel_h &&
                     2 * o.padding_w <= o.kernel_w,
                 op, ": padding ", o.padding_h, " x ", o.padding_w, " must be at most half the kernel ", o.kernel_h,
                 " x ", o.kernel_w);
  FOREDIFF_CHECK(x.size(2) + 2 * o.padding_h >= o.kernel_h && x.size(3) + 2 * o.padding_w >= o.kernel_w, op,
                 ": input ", to_string(x.shape()), " padded by ", o.padding_h, " x ", o.padding_w,
                 " is smaller than the kernel ", o.kernel_h, " x ", o.kernel_w);
}

namespace detail {
// The first maximum in row-major order of plane[h0:h1, w0:w1] (row length W) and its index; a NaN wins
// over any number (it propagates), as in PyTorch.
template <class T>
void window_max(const T* plane, int64_t W, int64_t h0, int64_t h1, int64_t w0, int64_t w1, T* best, int64_t* at) {
  *best = -std::numeric_limits<T>::infinity();
  *at = h0 * W + w0;
  for (int64_t h = h0; h < h1; ++h)
    for (int64_t w = w0; w < w1; ++w) {
      const T v = plane[h * W + w];
      if (std::isnan(v)) {
        *best = v;
        *at = h * W + w;
        return;
      }
      if (v > *best) {
        *best = v;
        *at = h * W + w;
      }
    }
}
}  // namespace detail

// max_pool2d as torch.nn.functional.max_pool2d (dilation 1, ceil_mode false) with the indices its
// backward needs.
template <class T>
MaxPool2dResult<T> max_pool2d_with_indices(const Tensor<T>& x, const MaxPool2dOptions& o) {
  check_max_pool2d_args(x, o);
  const int64_t B = x.size(0), C = x.size(1), H = x.size(2), W = x.size(3);
  const int64_t Ho = max_pool2d_output_size(H, o.kernel_h, o.stride_h, o.padding_h);
  const int64_t Wo = max_pool2d_output_size(W, o.kernel_w, o.stride_w, o.padding_w);
  const Tensor<T> xc = x.contiguous();
  MaxPool2dResult<T> r{Tensor<T>::uninitialized({B, C, Ho, Wo}), Tensor<int64_t>::uninitialized({B, C, Ho, Wo})};
  const T* xp = xc.data();
  T* yp = r.values.data();
  int64_t* ip = r.indices.data();
  detail::for_each_plane(B * C, static_cast<double>(B * C * Ho * Wo) * static_cast<double>(o.kernel_h * o.kernel_w),
                         [&](int64_t p) {
    for (int64_t oh = 0; oh < Ho; ++oh) {
      const int64_t h0 = std::max<int64_t>(0, oh * o.stride_h - o.padding_h);
      const int64_t h1 = std::min(H, oh * o.stride_h - o.padding_h + o.kernel_h);
      for (int64_t ow = 0; ow < Wo; ++ow) {
        const int64_t w0 = std::max<int64_t>(0, ow * o.stride_w - o.padding_w);
        const int64_t w1 = std::min(W, ow * o.stride_w - o.padding_w + o.kernel_w);
        const int64_t out = (p * Ho + oh) * Wo + ow;
        detail::window_max(xp + p * H * W, W, h0, h1, w0, w1, yp + out, ip + out);
      }
    }
  });
  return r;
}

template <class T>
Tensor<T> max_pool2d(const Tensor<T>& x, const MaxPool2dOptions& o) {
  return max_pool2d_with_indices(x, o).values;
}

// Gradient of max_pool2d: each output's cotangent is added at the input index the forward chose.
template <class T>
Tensor<T> max_pool2d_backward(const Tensor<T>& g, const Tensor<int64_t>& indices, const Shape& x_shape) {
  const int64_t B = x_shape[0], C = x_shape[1], HW = x_shape[2] * x_shape[3], P = g.size(2) * g.size(3);
  const Tensor<T> gc = g.contiguous();
  Tensor<T> dx(x_shape);
  const T* gp = gc.data();
  const int64_t* ip = indices.data();
  T* dp = dx.data();
  detail::for_each_plane(B * C, static_cast<double>(B * C * P), [&](int64_t p) {
    for (int64_t i = 0; i < P; ++i) dp[p * HW + ip[p * P + i]] += gp[p * P + i];
  });
  return dx;
}

namespace detail {
// torch's adaptive pooling bins of an input of length L into n outputs: output i reads [start, end).
struct AdaptiveBins {
  int64_t L, n;
  int64_t start(int64_t i) const { return (i * L) / n; }
  int64_t end(int64_t i) const { return ((i + 1) * L + n - 1) / n; }
};

// f(out_index, h0, h1, w0, w1) for every output of one plane, with its bin.
template <class F>
void for_each_adaptive_bin(const AdaptiveBins& bh, const AdaptiveBins& bw, F&& f) {
  for (int64_t oh = 0; oh < bh.n; ++oh)
    for (int64_t ow = 0; ow < bw.n; ++ow) f(oh * bw.n + ow, bh.start(oh), bh.end(oh), bw.start(ow), bw.end(ow));
}
}  // namespace detail

// adaptive_avg_pool2d as torch.nn.functional.adaptive_avg_pool2d: x [B, C, H, W] -> [B, C, out_h, out_w].
template <class T>
Tensor<T> adaptive_avg_pool2d(const Tensor<T>& x, int64_t out_h, int64_t out_w) {
  using A = accumulate_t<T>;
  const char* op = "adaptive_avg_pool2d";
  detail::check_image_batch(x, op);
  FOREDIFF_CHECK(out_h > 0 && out_w > 0, op, ": output size must be positive, got ", out_h, " x ", out_w);
  FOREDIFF_CHECK(x.size(2) > 0 && x.size(3) > 0, op, ": input ", to_string(x.shape()), " has an empty plane");
  const int64_t B = x.size(0), C = x.size(1), H = x.size(2), W = x.size(3);
  const detail::AdaptiveBins bh{H, out_h}, bw{W, out_w};
  const Tensor<T> xc = x.contiguous();
  Tensor<T> out = Tensor<T>::uninitialized({B, C, out_h, out_w});
  const T* xp = xc.data();
  T* yp = out.data();
  detail::for_each_plane(B * C, static_cast<double>(x.numel()), [&](int64_t p) {
    const T* plane = xp + p * H * W;
    detail::for_each_adaptive_bin(bh, bw, [&](int64_t o, int64_t h0, int64_t h1, int64_t w0, int64_t w1) {
      A s = 0;
      for (int64_t h = h0; h < h1; ++h)
        for (int64_t w = w0; w < w1; ++w) s += static_cast<A>(plane[h * W + w]);
      yp[p * out_h * out_w + o] = static_cast<T>(s / static_cast<A>((h1 - h0) * (w1 - w0)));
    });
  });
  return out;
}

// Gradient of adaptive_avg_pool2d: each output's cotangent, divided by its bin's size, goes to the bin.
template <class T>
Tensor<T> adaptive_avg_pool2d_backward(const Tensor<T>& g, const Shape& x_shape) {
  const int64_t B = x_shape[0], C = x_shape[1], H = x_shape[2], W = x_shape[3];
  const int64_t out_h = g.size(2), out_w = g.size(3);
  const detail::AdaptiveBins bh{H, out_h}, bw{W, out_w};
  const Tensor<T> gc = g.contiguous();
  Tensor<T> dx(x_shape);
  const T* gp = gc.data();
  T* dp = dx.data();
  detail::for_each_plane(B * C, static_cast<double>(B * C * H * W), [&](int64_t p) {
    T* plane = dp + p * H * W;
    detail::for_each_adaptive_bin(bh, bw, [&](int64_t o, int64_t h0, int64_t h1, int64_t w0, int64_t w1) {
      const T v = gp[p * out_h * out_w + o] / static_cast<T>((h1 - h0) * (w1 - w0));
      for (int64_t h = h0; h < h1; ++h)
        for (int64_t w = w0; w < w1; ++w) plane[h * W + w] += v;
    });
  });
  return dx;
}

}  // namespace forediff
