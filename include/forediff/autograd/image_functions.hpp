// Differentiable image layers on Variables: conv2d, max_pool2d, adaptive_avg_pool2d, crop2d and
// spatial_softmax. Forward and backward are the explicit kernels of ops/conv2d, pool2d, crop and
// spatial_softmax. An absent bias is a default-constructed Variable<T>().
#pragma once

#include <vector>

#include "forediff/autograd/nn_functions.hpp"
#include "forediff/autograd/variable.hpp"
#include "forediff/ops/conv2d.hpp"
#include "forediff/ops/crop.hpp"
#include "forediff/ops/pool2d.hpp"
#include "forediff/ops/spatial_softmax.hpp"

namespace forediff {

template <class T>
Variable<T> conv2d(const Variable<T>& x, const Variable<T>& W, const Variable<T>& b = Variable<T>(),
                   const Conv2dOptions& o = {}) {
  const Tensor<T> out = conv2d(x.value(), W.value(), b.value(), o);
  // dx needs W, dW needs x.
  const Tensor<T> xv = detail::keep_if(W.requires_grad(), x.value());
  const Tensor<T> Wv = detail::keep_if(x.requires_grad(), W.value());
  const Shape x_shape = x.shape(), W_shape = W.shape();
  return Variable<T>::from_op(
      out, {x, W, b},
      [xv, Wv, x_shape, W_shape, o](const Tensor<T>& g, GradientSink<T>& s) {
        Tensor<T> dx, dW, db;
        conv2d_backward(g, xv, Wv, x_shape, W_shape, o, s.needs(0) ? &dx : nullptr,
                        s.needs(1) ? &dW : nullptr, s.needs(2) ? &db : nullptr);
        if (s.needs(0)) s.add(0, std::move(dx));
        if (s.needs(1)) s.add(1, std::move(dW));
        if (s.needs(2)) s.add(2, std::move(db));
      },
      "conv2d");
}

template <class T>
Variable<T> max_pool2d(const Variable<T>& x, const MaxPool2dOptions& o) {
  MaxPool2dResult<T> r = max_pool2d_with_indices(x.value(), o);
  const Tensor<int64_t> idx = r.indices;
  const Shape x_shape = x.shape();
  return Variable<T>::from_op(
      r.values, {x},
      [idx, x_shape](const Tensor<T>& g, GradientSink<T>& s) {
        s.add(0, max_pool2d_backward(g, idx, x_shape));
      },
      "max_pool2d");
}

template <class T>
Variable<T> adaptive_avg_pool2d(const Variable<T>& x, int64_t out_h, int64_t out_w) {
  const Shape x_shape = x.shape();
  return Variable<T>::from_op(
      adaptive_avg_pool2d(x.value(), out_h, out_w), {x},
      [x_shape](const Tensor<T>& g, GradientSink<T>& s) {
        s.add(0, adaptive_avg_pool2d_backward(g, x_shape));
      },
      "adaptive_avg_pool2d");
}

// One (top, left) offset per batch element; all crops are h x w.
template <class T>
Variable<T> crop2d(const Variable<T>& x, const std::vector<CropOffset>& offsets, int64_t h, int64_t w) {
  const Shape x_shape = x.shape();
  return Variable<T>::from_op(
      crop2d(x.value(), offsets, h, w), {x},
      [offsets, x_shape](const Tensor<T>& g, GradientSink<T>& s) {
        s.add(0, crop2d_backward(g, offsets, x_shape));
      },
      "crop2d");
}

// features [B, K, H, W] -> keypoints [B, K, 2]; temperature holds one value (a gradient reaches it when it
// requires grad, robomimic's learnable temperature); the grids are constants.
template <class T>
Variable<T> spatial_softmax(const Variable<T>& features, const Variable<T>& temperature,
                            const Tensor<T>& pos_x, const Tensor<T>& pos_y) {
  Tensor<T> attention;
  const Tensor<T> out = spatial_softmax(features.value(), temperature.value(), pos_x, pos_y, &attention);
  const Tensor<T> fv = detail::keep_if(temperature.requires_grad(), features.value());
  const Tensor<T> tv = temperature.value();
  const Shape f_shape = features.shape();
  return Variable<T>::from_op(
      out, {features, temperature},
      [fv, tv, pos_x, pos_y, attention, out, f_shape](const Tensor<T>& g, GradientSink<T>& s) {
        Tensor<T> df, dt;
        spatial_softmax_backward(g, fv, f_shape, tv, pos_x, pos_y, attention, out, s.needs(0) ? &df : nullptr,
                                 s.needs(1) ? &dt : nullptr);
        if (s.needs(0)) s.add(0, std::move(df));
        if (s.needs(1)) s.add(1, std::move(dt));
      },
      "spatial_softmax");
}

}  // namespace forediff
