// Elementwise kernels on plain tensors: unary maps and binary maps with NumPy/PyTorch broadcasting.
// Results are new contiguous tensors; inputs may be any strided view. Each element is computed
// independently, so results do not depend on the thread count.
#pragma once

#include <algorithm>
#include <cmath>

#include "forediff/core/tensor.hpp"

namespace forediff {

namespace detail {
inline constexpr int64_t kElementwiseChunk = 16384;
}

// out[i] = f(a[i]) for every element.
template <class T, class F>
Tensor<T> unary_map(const Tensor<T>& a, F f) {
  Tensor<T> out = Tensor<T>::uninitialized(a.shape());  // every element written below
  T* o = out.data();
  if (a.is_contiguous()) {
    const T* x = a.data();
    parallel_for_chunks(a.numel(), detail::kElementwiseChunk, [&](int64_t b, int64_t e) {
      for (int64_t i = b; i < e; ++i) o[i] = f(x[i]);
    }, 4.0 * static_cast<double>(a.numel()));
  } else {
    const T* x = a.data();
    const Shape& os = out.strides();
    detail::for_each_strided<2>(a.shape(), {&os, &a.strides()},
                                [&](const std::array<int64_t, 2>& off) { o[off[0]] = f(x[off[1]]); });
  }
  return out;
}

// out = f(a, b) with broadcasting; `op` names the caller in shape errors.
template <class T, class F>
Tensor<T> binary_map(const Tensor<T>& a, const Tensor<T>& b, F f, const char* op) {
  const Shape shape = broadcast_shapes(a.shape(), b.shape(), op);
  Tensor<T> out = Tensor<T>::uninitialized(shape);  // every element written below
  T* o = out.data();
  const T* x = a.data();
  const T* y = b.data();
  if (a.shape() == shape && b.shape() == shape && a.is_contiguous() && b.is_contiguous()) {
    parallel_for_chunks(out.numel(), detail::kElementwiseChunk, [&](int64_t s, int64_t e) {
      for (int64_t i = s; i < e; ++i) o[i] = f(x[i], y[i]);
    }, 4.0 * static_cast<double>(out.numel()));
    return out;
  }
  if (b.numel() == 1 && a.shape() == shape && a.is_contiguous()) {
    const T yv = y[0];
    parallel_for_chunks(out.numel(), detail::kElementwiseChunk, [&](int64_t s, int64_t e) {
      for (int64_t i = s; i < e; ++i) o[i] = f(x[i], yv);
    }, 4.0 * static_cast<double>(out.numel()));
    return out;
  }
  const Tensor<T> ae = a.expand(shape), be = b.expand(shape);
  const Shape& os = out.strides();
  detail::for_each_strided<3>(shape, {&os, &ae.strides(), &be.strides()},
                              [&](const std::array<int64_t, 3>& off) { o[off[0]] = f(x[off[1]], y[off[2]]); });
  return out;
}

// out = f(a, b, c) with broadcasting of all three (used by where and fused backward formulas).
template <class T, class F>
Tensor<T> ternary_map(const Tensor<T>& a, const Tensor<T>& b, const Tensor<T>& c, F f, const char* op) {
  const Shape shape = broadcast_shapes(broadcast_shapes(a.shape(), b.shape(), op), c.shape(), op);
  Tensor<T> out = Tensor<T>::uninitialized(shape);  // every element written below
  T* o = out.data();
  if (a.shape() == shape && b.shape() == shape && c.shape() == shape && a.is_contiguous() &&
      b.is_contiguous() && c.is_contiguous()) {
    const T *x = a.data(), *y = b.data(), *z = c.data();
    parallel_for_chunks(out.numel(), detail::kElementwiseChunk, [&](int64_t s, int64_t e) {
      for (int64_t i = s; i < e; ++i) o[i] = f(x[i], y[i], z[i]);
    }, 4.0 * static_cast<double>(out.numel()));
    return out;
  }
  const Tensor<T> ae = a.expand(shape), be = b.expand(shape), ce = c.expand(shape);
  const T *x = ae.data(), *y = be.data(), *z = ce.data();
  const Shape& os = out.strides();
  detail::for_each_strided<4>(shape, {&os, &ae.strides(), &be.strides(), &ce.strides()},
                              [&](const std::array<int64_t, 4>& off) {
                                o[off[0]] = f(x[off[1]], y[off[2]], z[off[3]]);
                              });
  return out;
}

// Scalar functions shared by the forward kernels and their derivatives.
namespace scalar {
template <class T> T sigmoid(T x) { return x >= T(0) ? T(1) / (T(1) + std::exp(-x)) : std::exp(x) / (T(1) + std::exp(x)); }
// PyTorch's softplus with beta 1 and threshold 20: linear above the threshold.
template <class T> T softplus(T x) { return x > T(20) ? x : std::log1p(std::exp(x)); }
// mish(x) = x tanh(softplus(x)). With n = e^x and w = n (n + 2) = (1 + n)^2 - 1, tanh(log1p(n)) =
// w / (w + 2): one exp instead of exp, log1p and tanh (no cancellation: every term is positive). Above
// softplus' threshold 20, tanh(x) rounds to 1 and mish(x) = x, as in PyTorch.
template <class T> T mish(T x) {
  if (x > T(20)) return x;
  const T n = std::exp(x), w = n * (n + T(2));
  return x * (w / (w + T(2)));
}
// d/dx = tanh(sp) + x (1 - tanh(sp)^2) sigmoid(x), where 1 - tanh^2 = 4 (w + 1) / (w + 2)^2 and
// sigmoid(x) = n / (1 + n).
template <class T> T mish_grad(T x) {
  if (x > T(20)) return T(1);
  const T n = std::exp(x), w = n * (n + T(2)), d = w + T(2);
  return w / d + x * (T(4) * (w + T(1)) / (d * d)) * (n / (T(1) + n));
}
template <class T> T silu(T x) { return x * sigmoid(x); }
template <class T> T silu_grad(T x) {
  const T s = sigmoid(x);
  return s * (T(1) + x * (T(1) - s));
}
}  // namespace scalar

#define FOREDIFF_UNARY_OP(name, expr)                                   \
  template <class T>                                                    \
  Tensor<T> name(const Tensor<T>& a) {                                  \
    return unary_map(a, [](T x) { return expr; });                      \
  }
FOREDIFF_UNARY_OP(neg, -x)
FOREDIFF_UNARY_OP(exp, std::exp(x))
FOREDIFF_UNARY_OP(log, std::log(x))
FOREDIFF_UNARY_OP(sqrt, std::sqrt(x))
FOREDIFF_UNARY_OP(rsqrt, T(1) / std::sqrt(x))
FOREDIFF_UNARY_OP(sin, std::sin(x))
FOREDIFF_UNARY_OP(cos, std::cos(x))
FOREDIFF_UNARY_OP(tanh, std::tanh(x))
FOREDIFF_UNARY_OP(sigmoid, scalar::sigmoid(x))
FOREDIFF_UNARY_OP(relu, x <= T(0) ? T(0) : x)  // NaN passes through, as in PyTorch
FOREDIFF_UNARY_OP(softplus, scalar::softplus(x))
FOREDIFF_UNARY_OP(mish, scalar::mish(x))
FOREDIFF_UNARY_OP(silu, scalar::silu(x))
FOREDIFF_UNARY_OP(abs, std::abs(x))
FOREDIFF_UNARY_OP(square, x * x)
#undef FOREDIFF_UNARY_OP

template <class T> Tensor<T> add(const Tensor<T>& a, const Tensor<T>& b) { return binary_map(a, b, [](T x, T y) { return x + y; }, "add"); }
template <class T> Tensor<T> sub(const Tensor<T>& a, const Tensor<T>& b) { return binary_map(a, b, [](T x, T y) { return x - y; }, "sub"); }
template <class T> Tensor<T> mul(const Tensor<T>& a, const Tensor<T>& b) { return binary_map(a, b, [](T x, T y) { return x * y; }, "mul"); }
template <class T> Tensor<T> div(const Tensor<T>& a, const Tensor<T>& b) { return binary_map(a, b, [](T x, T y) { return x / y; }, "div"); }
template <class T> Tensor<T> pow(const Tensor<T>& a, const Tensor<T>& b) { return binary_map(a, b, [](T x, T y) { return std::pow(x, y); }, "pow"); }
template <class T> Tensor<T> pow(const Tensor<T>& a, T exponent) { return unary_map(a, [exponent](T x) { return std::pow(x, exponent); }); }
template <class T> Tensor<T> add_scalar(const Tensor<T>& a, T s) { return unary_map(a, [s](T x) { return x + s; }); }
template <class T> Tensor<T> mul_scalar(const Tensor<T>& a, T s) { return unary_map(a, [s](T x) { return x * s; }); }
template <class T> Tensor<T> clamp(const Tensor<T>& a, T lo, T hi) {
  FOREDIFF_CHECK(!(lo > hi), "clamp: min (", lo, ") is greater than max (", hi, ")");
  return unary_map(a, [lo, hi](T x) { return std::min(std::max(x, lo), hi); });
}
// where(cond, a, b): cond is nonzero -> a, else b; all three broadcast.
template <class T> Tensor<T> where(const Tensor<T>& cond, const Tensor<T>& a, const Tensor<T>& b) {
  return ternary_map(cond, a, b, [](T c, T x, T y) { return c != T(0) ? x : y; }, "where");
}

// In-place a += b (b broadcast to a's shape); a must be contiguous or a unique view.
template <class T>
void add_(Tensor<T>& a, const Tensor<T>& b) {
  const Tensor<T> be = b.expand(a.shape());
  T* o = a.data();
  const T* y = be.data();
  if (a.is_contiguous() && be.is_contiguous()) {
    parallel_for_chunks(a.numel(), detail::kElementwiseChunk, [&](int64_t s, int64_t e) {
      for (int64_t i = s; i < e; ++i) o[i] += y[i];
    }, 2.0 * static_cast<double>(a.numel()));
    return;
  }
  detail::for_each_strided<2>(a.shape(), {&a.strides(), &be.strides()},
                              [&](const std::array<int64_t, 2>& off) { o[off[0]] += y[off[1]]; });
}

template <class T> Tensor<T> operator+(const Tensor<T>& a, const Tensor<T>& b) { return add(a, b); }
template <class T> Tensor<T> operator-(const Tensor<T>& a, const Tensor<T>& b) { return sub(a, b); }
template <class T> Tensor<T> operator*(const Tensor<T>& a, const Tensor<T>& b) { return mul(a, b); }
template <class T> Tensor<T> operator/(const Tensor<T>& a, const Tensor<T>& b) { return div(a, b); }
template <class T> Tensor<T> operator-(const Tensor<T>& a) { return neg(a); }

}  // namespace forediff
