// Spatial soft-argmax on plain tensors, as robomimic's SpatialSoftmax computes it after its keypoint
// convolution: per (batch, keypoint) plane, attention = softmax(feature / temperature) over the H * W
// positions, and the keypoint is the attention-weighted mean of the position grids (pos_x, pos_y).
// Also the grids themselves (numpy's linspace(-1, 1, n) meshgrid, x varying along the width, rounded to
// float32 as robomimic stores them). Each plane is one task: results do not depend on the thread count.
#pragma once

#include <algorithm>
#include <cmath>
#include <vector>

#include "forediff/core/tensor.hpp"
#include "forediff/ops/image_planes.hpp"

namespace forediff {

// numpy.linspace(-1, 1, n): -1 + i * (2 / (n - 1)), the last point exactly 1 (a single point is -1).
inline std::vector<double> linspace_minus_one_to_one(int64_t n) {
  std::vector<double> v(static_cast<size_t>(n));
  const double step = n > 1 ? 2.0 / static_cast<double>(n - 1) : 0.0;
  for (int64_t i = 0; i < n; ++i) v[static_cast<size_t>(i)] = static_cast<double>(i) * step + -1.0;
  if (n > 1) v.back() = 1.0;
  return v;
}

// robomimic's pos_x / pos_y buffers [1, H * W]: pos_x[h * W + w] = linspace(W)[w], pos_y = linspace(H)[h].
template <class T>
void spatial_softmax_grids(int64_t H, int64_t W, Tensor<T>* pos_x, Tensor<T>* pos_y) {
  FOREDIFF_CHECK(H > 0 && W > 0, "spatial_softmax: feature map ", H, " x ", W, " must be non-empty");
  const std::vector<double> lx = linspace_minus_one_to_one(W), ly = linspace_minus_one_to_one(H);
  *pos_x = Tensor<T>({1, H * W});
  *pos_y = Tensor<T>({1, H * W});
  for (int64_t h = 0; h < H; ++h)
    for (int64_t w = 0; w < W; ++w) {
      pos_x->data()[h * W + w] = static_cast<T>(static_cast<float>(lx[static_cast<size_t>(w)]));
      pos_y->data()[h * W + w] = static_cast<T>(static_cast<float>(ly[static_cast<size_t>(h)]));
    }
}

template <class T>
void check_spatial_softmax_args(const Tensor<T>& features, const Tensor<T>& temperature,
                                const Tensor<T>& pos_x, const Tensor<T>& pos_y) {
  const char* op = "spatial_softmax";
  detail::check_image_batch(features, op, "features");
  const int64_t P = features.size(2) * features.size(3);
  FOREDIFF_CHECK(P > 0, op, ": features ", to_string(features.shape()), " have an empty plane");
  FOREDIFF_CHECK(temperature.defined() && temperature.numel() == 1, op, ": temperature must hold one value");
  FOREDIFF_CHECK(pos_x.defined() && pos_y.defined() && pos_x.numel() == P && pos_y.numel() == P, op,
                 ": position grids must hold ", P, " values for features ", to_string(features.shape()));
}

// features [B, K, H, W] -> keypoints [B, K, 2] (expected x, expected y). Fills *attention ([B * K, H * W],
// the softmax the backward needs) when given.
template <class T>
Tensor<T> spatial_softmax(const Tensor<T>& features, const Tensor<T>& temperature, const Tensor<T>& pos_x,
                          const Tensor<T>& pos_y, Tensor<T>* attention = nullptr) {
  using A = accumulate_t<T>;
  check_spatial_softmax_args(features, temperature, pos_x, pos_y);
  const int64_t B = features.size(0), K = features.size(1), P = features.size(2) * features.size(3);
  const Tensor<T> fc = features.contiguous(), px = pos_x.contiguous(), py = pos_y.contiguous();
  const T t = temperature.contiguous().data()[0];
  Tensor<T> out = Tensor<T>::uninitialized({B, K, 2});
  Tensor<T> att = Tensor<T>::uninitialized({B * K, P});
  const T* fp = fc.data();
  T* ap = att.data();
  T* yp = out.data();
  detail::for_each_plane(B * K, 8.0 * static_cast<double>(B * K * P), [&](int64_t r) {
    const T* f = fp + r * P;
    T* a = ap + r * P;
    T m = f[0] / t;
    for (int64_t i = 1; i < P; ++i) m = std::max(m, f[i] / t);
    A s = 0;
    for (int64_t i = 0; i < P; ++i) {
      a[i] = std::exp(f[i] / t - m);
      s += static_cast<A>(a[i]);
    }
    const T inv = static_cast<T>(A(1) / s);
    A ex = 0, ey = 0;
    for (int64_t i = 0; i < P; ++i) {
      a[i] *= inv;
      ex += static_cast<A>(a[i]) * static_cast<A>(px.data()[i]);
      ey += static_cast<A>(a[i]) * static_cast<A>(py.data()[i]);
    }
    yp[2 * r] = static_cast<T>(ex);
    yp[2 * r + 1] = static_cast<T>(ey);
  });
  if (attention) *attention = att;
  return out;
}

// Gradients of spatial_softmax for the cotangent g [B, K, 2], from the forward's attention and output.
// With z = f / t: dz_i = a_i * (gx (px_i - ex) + gy (py_i - ey)), df = dz / t, dt = -sum f dz / t^2.
// Null outputs are skipped; dtemperature has the temperature's shape. The features are read only for
// dtemperature (they may be undefined otherwise).
template <class T>
void spatial_softmax_backward(const Tensor<T>& g, const Tensor<T>& features, const Shape& features_shape,
                              const Tensor<T>& temperature, const Tensor<T>& pos_x, const Tensor<T>& pos_y,
                              const Tensor<T>& attention, const Tensor<T>& output, Tensor<T>* dfeatures,
                              Tensor<T>* dtemperature) {
  using A = accumulate_t<T>;
  const int64_t R = features_shape[0] * features_shape[1], P = features_shape[2] * features_shape[3];
  const Tensor<T> gc = g.contiguous(), px = pos_x.contiguous(), py = pos_y.contiguous();
  const Tensor<T> fc = dtemperature ? features.contiguous() : Tensor<T>();
  const Tensor<T> yc = output.contiguous();
  const T t = temperature.contiguous().data()[0];
  if (dfeatures) *dfeatures = Tensor<T>::uninitialized(features_shape);
  std::vector<A> dt_rows(static_cast<size_t>(R), A(0));
  const T* ap = attention.data();
  const T* fp = dtemperature ? fc.data() : nullptr;
  detail::for_each_plane(R, 8.0 * static_cast<double>(R * P), [&](int64_t r) {
    const A gx = static_cast<A>(gc.data()[2 * r]), gy = static_cast<A>(gc.data()[2 * r + 1]);
    const A ex = static_cast<A>(yc.data()[2 * r]), ey = static_cast<A>(yc.data()[2 * r + 1]);
    const T* a = ap + r * P;
    const T* f = fp ? fp + r * P : nullptr;
    A dt = 0;
    for (int64_t i = 0; i < P; ++i) {
      const A dz = static_cast<A>(a[i]) *
                   (gx * (static_cast<A>(px.data()[i]) - ex) + gy * (static_cast<A>(py.data()[i]) - ey));
      if (dfeatures) dfeatures->data()[r * P + i] = static_cast<T>(dz / static_cast<A>(t));
      if (f) dt += static_cast<A>(f[i]) * dz;
    }
    dt_rows[static_cast<size_t>(r)] = dt;
  });
  if (dtemperature) {
    A s = 0;
    for (A v : dt_rows) s += v;
    *dtemperature =
        Tensor<T>::full(temperature.shape(), static_cast<T>(-s / (static_cast<A>(t) * static_cast<A>(t))));
  }
}

}  // namespace forediff
