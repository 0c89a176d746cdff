// Differentiable network layers on Variables: linear, conv1d, conv_transpose1d, group_norm, layer_norm
// and mse_loss. Forward and backward are the explicit kernels of ops/ (GEMM, im2col, col2im, fused norm
// formulas), not compositions of small ops. An absent bias or weight is a default-constructed
// Variable<T>() (its value() is undefined).
#pragma once

#include <string>
#include <type_traits>

#include "forediff/autograd/variable.hpp"
#include "forediff/ops/conv.hpp"
#include "forediff/ops/linear.hpp"
#include "forediff/ops/loss.hpp"
#include "forediff/ops/norm.hpp"

namespace forediff {

namespace detail {
// Keeps t only when `keep` (the closures capture what their backward needs, nothing more).
template <class T>
Tensor<T> keep_if(bool keep, const Tensor<T>& t) {
  return keep ? t : Tensor<T>();
}
}  // namespace detail

// y = x W^T + b; x [..., in], W [out, in], b [out] or absent.
template <class T>
Variable<T> linear(const Variable<T>& x, const Variable<T>& W, const Variable<T>& b = Variable<T>()) {
  const Tensor<T> out = linear(x.value(), W.value(), b.value());
  // dx needs W, dW needs x.
  const Tensor<T> xv = detail::keep_if(W.requires_grad(), x.value());
  const Tensor<T> Wv = detail::keep_if(x.requires_grad(), W.value());
  return Variable<T>::from_op(out, {x, W, b}, [xv, Wv](const Tensor<T>& g, GradientSink<T>& s) {
    Tensor<T> dx, dW, db;
    linear_backward(g, xv, Wv, s.needs(0) ? &dx : nullptr, s.needs(1) ? &dW : nullptr, s.needs(2) ? &db : nullptr);
    if (s.needs(0)) s.add(0, std::move(dx));
    if (s.needs(1)) s.add(1, std::move(dW));
    if (s.needs(2)) s.add(2, std::move(db));
  }, "linear");
}

template <class T>
Variable<T> conv1d(const Variable<T>& x, const Variable<T>& W, const Variable<T>& b = Variable<T>(),
                   int64_t stride = 1, int64_t padding = 0, int64_t dilation = 1, int64_t groups = 1) {
  Conv1dOptions o;
  o.stride = stride;
  o.padding = padding;
  o.dilation = dilation;
  o.groups = groups;
  const Tensor<T> out = conv1d(x.value(), W.value(), b.value(), o);
  const Tensor<T> xv = detail::keep_if(W.requires_grad(), x.value());
  const Tensor<T> Wv = detail::keep_if(x.requires_grad(), W.value());
  const Shape x_shape = x.shape(), W_shape = W.shape();
  return Variable<T>::from_op(out, {x, W, b}, [xv, Wv, x_shape, W_shape, o](const Tensor<T>& g, GradientSink<T>& s) {
    Tensor<T> dx, dW, db;
    conv1d_backward(g, xv, Wv, x_shape, W_shape, o, s.needs(0) ? &dx : nullptr, s.needs(1) ? &dW : nullptr,
                    s.needs(2) ? &db : nullptr);
    if (s.needs(0)) s.add(0, std::move(dx));
    if (s.needs(1)) s.add(1, std::move(dW));
    if (s.needs(2)) s.add(2, std::move(db));
  }, "conv1d");
}

template <class T>
Variable<T> conv_transpose1d(const Variable<T>& x, const Variable<T>& W, const Variable<T>& b = Variable<T>(),
                             int64_t stride = 1, int64_t padding = 0, int64_t output_padding = 0, int64_t groups = 1,
                             int64_t dilation = 1) {
  Conv1dOptions o;
  o.stride = stride;
  o.padding = padding;
  o.output_padding = output_padding;
  o.groups = groups;
  o.dilation = dilation;
  const Tensor<T> out = conv_transpose1d(x.value(), W.value(), b.value(), o);
  const Tensor<T> xv = detail::keep_if(W.requires_grad(), x.value());
  const Tensor<T> Wv = detail::keep_if(x.requires_grad(), W.value());
  const Shape x_shape = x.shape(), W_shape = W.shape();
  return Variable<T>::from_op(out, {x, W, b}, [xv, Wv, x_shape, W_shape, o](const Tensor<T>& g, GradientSink<T>& s) {
    Tensor<T> dx, dW, db;
    conv_transpose1d_backward(g, xv, Wv, x_shape, W_shape, o, s.needs(0) ? &dx : nullptr, s.needs(1) ? &dW : nullptr,
                              s.needs(2) ? &db : nullptr);
    if (s.needs(0)) s.add(0, std::move(dx));
    if (s.needs(1)) s.add(1, std::move(dW));
    if (s.needs(2)) s.add(2, std::move(db));
  }, "conv_transpose1d");
}

// group_norm over x [B, C, ...] with `groups` groups; weight/bias [C] or absent.
template <class T>
Variable<T> group_norm(const Variable<T>& x, int64_t groups, const Variable<T>& weight = Variable<T>(),
                       const Variable<T>& bias = Variable<T>(), double eps = 1e-5) {
  NormStats<T> stats;
  const Tensor<T> out = group_norm(x.value(), groups, weight.value(), bias.value(), eps, &stats);
  const Tensor<T> xv = x.value(), wv = weight.value();
  return Variable<T>::from_op(out, {x, weight, bias}, [xv, wv, stats, groups](const Tensor<T>& g, GradientSink<T>& s) {
    Tensor<T> dx, dw, db;
    group_norm_backward(g, xv, groups, wv, stats, s.needs(0) ? &dx : nullptr, s.needs(1) ? &dw : nullptr,
                        s.needs(2) ? &db : nullptr);
    if (s.needs(0)) s.add(0, std::move(dx));
    if (s.needs(1)) s.add(1, std::move(dw));
    if (s.needs(2)) s.add(2, std::move(db));
  }, "group_norm");
}

// layer_norm over the trailing dims normalized_shape; weight/bias of that shape or absent.
template <class T>
Variable<T> layer_norm(const Variable<T>& x, const Shape& normalized_shape, const Variable<T>& weight = Variable<T>(),
                       const Variable<T>& bias = Variable<T>(), double eps = 1e-5) {
  NormStats<T> stats;
  const Tensor<T> out = layer_norm(x.value(), normalized_shape, weight.value(), bias.value(), eps, &stats);
  const Tensor<T> xv = x.value(), wv = weight.value();
  return Variable<T>::from_op(out, {x, weight, bias},
                              [xv, wv, stats, normalized_shape](const Tensor<T>& g, GradientSink<T>& s) {
    Tensor<T> dx, dw, db;
    layer_norm_backward(g, xv, normalized_shape, wv, stats, s.needs(0) ? &dx : nullptr, s.needs(1) ? &dw : nullptr,
                        s.needs(2) ? &db : nullptr);
    if (s.needs(0)) s.add(0, std::move(dx));
    if (s.needs(1)) s.add(1, std::move(dw));
    if (s.needs(2)) s.add(2, std::move(db));
  }, "layer_norm");
}

// layer_norm over the last normalized_ndim dims (an integer; pass a Shape to name the dims' sizes).
template <class T, class I, std::enable_if_t<std::is_integral_v<I>, int> = 0>
Variable<T> layer_norm(const Variable<T>& x, I normalized_ndim, const Variable<T>& weight = Variable<T>(),
                       const Variable<T>& bias = Variable<T>(), double eps = 1e-5) {
  return layer_norm(x, trailing_shape(x.shape(), static_cast<int64_t>(normalized_ndim), "layer_norm"), weight, bias,
                    eps);
}

// mse_loss(a, b) with reduction "mean" (default), "sum" or "none"; a and b broadcast.
template <class T>
Variable<T> mse_loss(const Variable<T>& a, const Variable<T>& b, const std::string& reduction = "mean") {
  const Reduction r = parse_reduction(reduction, "mse_loss");
  FOREDIFF_CHECK(a.value().defined() && b.value().defined(), "mse_loss: input and target must be defined");
  const Tensor<T> diff = sub(a.value(), b.value());  // broadcast shape
  const Tensor<T> out = reduce_loss(unary_map(diff, [](T d) { return d * d; }), r);
  return Variable<T>::from_op(out, {a, b}, [diff, r](const Tensor<T>& g, GradientSink<T>& s) {
    Tensor<T> ga;
    if (r == Reduction::None) {
      ga = binary_map(diff, g, [](T d, T gi) { return T(2) * d * gi; }, "mse_loss backward");
    } else {
      const T scale = T(2) * g.item() / (r == Reduction::Mean ? static_cast<T>(diff.numel()) : T(1));
      ga = unary_map(diff, [scale](T d) { return scale * d; });
    }
    s.add(0, ga);
    if (s.needs(1)) s.add(1, neg(ga));
  }, "mse_loss");
}

}  // namespace forediff
