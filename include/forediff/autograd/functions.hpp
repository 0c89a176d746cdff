// Differentiable operations on Variables: elementwise math, reductions, matmul, joining, indexing
// and views. Each forward calls the plain kernel from ops/; each backward is written once here and
// hands gradients of the broadcast shape to the sink, which reduces them to the input's shape.
// At non-smooth points gradients follow PyTorch: relu'(0) = 0, abs'(0) = 0, clamp passes the gradient
// at its edges (min <= x <= max), max/min along a dim send it to the index they return.
#pragma once

#include <cmath>
#include <limits>
#include <vector>

#include "forediff/autograd/variable.hpp"
#include "forediff/ops/elementwise.hpp"
#include "forediff/ops/gemm.hpp"
#include "forediff/ops/indexing.hpp"
#include "forediff/ops/reduce.hpp"

namespace forediff {

// ---- binary elementwise ----
template <class T>
Variable<T> add(const Variable<T>& a, const Variable<T>& b) {
  return Variable<T>::from_op(add(a.value(), b.value()), {a, b}, [](const Tensor<T>& g, GradientSink<T>& s) {
    s.add(0, g);
    s.add(1, g);
  }, "add");
}

template <class T>
Variable<T> sub(const Variable<T>& a, const Variable<T>& b) {
  return Variable<T>::from_op(sub(a.value(), b.value()), {a, b}, [](const Tensor<T>& g, GradientSink<T>& s) {
    s.add(0, g);
    if (s.needs(1)) s.add(1, neg(g));
  }, "sub");
}

template <class T>
Variable<T> mul(const Variable<T>& a, const Variable<T>& b) {
  // Keep each operand only if the other one's gradient needs it.
  const Tensor<T> av = b.requires_grad() ? a.value() : Tensor<T>();
  const Tensor<T> bv = a.requires_grad() ? b.value() : Tensor<T>();
  return Variable<T>::from_op(mul(a.value(), b.value()), {a, b}, [av, bv](const Tensor<T>& g, GradientSink<T>& s) {
    if (s.needs(0)) s.add(0, mul(g, bv));
    if (s.needs(1)) s.add(1, mul(g, av));
  }, "mul");
}

template <class T>
Variable<T> div(const Variable<T>& a, const Variable<T>& b) {
  const Tensor<T> av = a.value(), bv = b.value();
  return Variable<T>::from_op(div(av, bv), {a, b}, [av, bv](const Tensor<T>& g, GradientSink<T>& s) {
    if (s.needs(0)) s.add(0, div(g, bv));
    if (s.needs(1))
      s.add(1, ternary_map(g, av, bv, [](T gi, T x, T y) { return -gi * x / (y * y); }, "div backward"));
  }, "div");
}

// x ** y elementwise. d/dy = x^y log x, taken as 0 where x == 0 and y >= 0 (PyTorch's convention).
template <class T>
Variable<T> pow(const Variable<T>& a, const Variable<T>& b) {
  const Tensor<T> av = a.value(), bv = b.value();
  Tensor<T> out = pow(av, bv);
  return Variable<T>::from_op(out, {a, b}, [av, bv, out](const Tensor<T>& g, GradientSink<T>& s) {
    if (s.needs(0))
      s.add(0, ternary_map(g, av, bv, [](T gi, T x, T y) { return y == T(0) ? T(0) : gi * y * std::pow(x, y - T(1)); },
                           "pow backward"));
    if (s.needs(1)) {
      const Tensor<T> gx = mul(g, out);
      s.add(1, ternary_map(gx, av, bv, [](T gi, T x, T y) { return (x == T(0) && y >= T(0)) ? T(0) : gi * std::log(x); },
                           "pow backward"));
    }
  }, "pow");
}

template <class T>
Variable<T> pow(const Variable<T>& a, T exponent) {
  const Tensor<T> av = a.value();
  return Variable<T>::from_op(pow(av, exponent), {a}, [av, exponent](const Tensor<T>& g, GradientSink<T>& s) {
    s.add(0, binary_map(g, av, [exponent](T gi, T x) {
      return exponent == T(0) ? T(0) : gi * exponent * std::pow(x, exponent - T(1));
    }, "pow backward"));
  }, "pow");
}

template <class T>
Variable<T> add_scalar(const Variable<T>& a, T c) {
  return Variable<T>::from_op(add_scalar(a.value(), c), {a}, [](const Tensor<T>& g, GradientSink<T>& s) { s.add(0, g); },
                              "add_scalar");
}
template <class T>
Variable<T> mul_scalar(const Variable<T>& a, T c) {
  return Variable<T>::from_op(mul_scalar(a.value(), c), {a},
                              [c](const Tensor<T>& g, GradientSink<T>& s) { s.add(0, mul_scalar(g, c)); }, "mul_scalar");
}

template <class T> Variable<T> operator+(const Variable<T>& a, const Variable<T>& b) { return add(a, b); }
template <class T> Variable<T> operator-(const Variable<T>& a, const Variable<T>& b) { return sub(a, b); }
template <class T> Variable<T> operator*(const Variable<T>& a, const Variable<T>& b) { return mul(a, b); }
template <class T> Variable<T> operator/(const Variable<T>& a, const Variable<T>& b) { return div(a, b); }

// ---- unary elementwise: forward kernel plus derivative in terms of input x and output y ----
namespace detail {
template <class T, class Forward, class Derivative>
Variable<T> unary_op(const Variable<T>& a, Forward forward, Derivative derivative, const char* name) {
  const Tensor<T> x = a.value();
  Tensor<T> y = forward(x);
  return Variable<T>::from_op(y, {a}, [x, y, derivative, name](const Tensor<T>& g, GradientSink<T>& s) {
    s.add(0, ternary_map(g, x, y, [derivative](T gi, T xi, T yi) { return gi * derivative(xi, yi); }, name));
  }, name);
}
}  // namespace detail

#define FOREDIFF_UNARY_VARIABLE(name, derivative_expr)                                         \
  template <class T>                                                                           \
  Variable<T> name(const Variable<T>& a) {                                                     \
    return detail::unary_op(a, [](const Tensor<T>& x) { return name(x); },                     \
                            [](T x, T y) { (void)x; (void)y; return derivative_expr; }, #name); \
  }
FOREDIFF_UNARY_VARIABLE(neg, T(-1))
FOREDIFF_UNARY_VARIABLE(exp, y)
FOREDIFF_UNARY_VARIABLE(log, T(1) / x)
FOREDIFF_UNARY_VARIABLE(sqrt, T(0.5) / y)
FOREDIFF_UNARY_VARIABLE(rsqrt, T(-0.5) * y * y * y)
FOREDIFF_UNARY_VARIABLE(sin, std::cos(x))
FOREDIFF_UNARY_VARIABLE(cos, -std::sin(x))
FOREDIFF_UNARY_VARIABLE(tanh, T(1) - y * y)
FOREDIFF_UNARY_VARIABLE(sigmoid, y * (T(1) - y))
FOREDIFF_UNARY_VARIABLE(softplus, x > T(20) ? T(1) : scalar::sigmoid(x))
FOREDIFF_UNARY_VARIABLE(mish, scalar::mish_grad(x))
FOREDIFF_UNARY_VARIABLE(silu, scalar::silu_grad(x))
FOREDIFF_UNARY_VARIABLE(abs, x > T(0) ? T(1) : (x < T(0) ? T(-1) : T(0)))
FOREDIFF_UNARY_VARIABLE(square, T(2) * x)
#undef FOREDIFF_UNARY_VARIABLE

// relu keeps only its output for the backward (y > 0 exactly where x > 0, NaN included), so the input
// can be freed once the forward has moved on; on large activations that halves what relu holds.
template <class T>
Variable<T> relu(const Variable<T>& a) {
  Tensor<T> y = relu(a.value());
  return Variable<T>::from_op(y, {a}, [y](const Tensor<T>& g, GradientSink<T>& s) {
    s.add(0, binary_map(g, y, [](T gi, T yi) { return yi > T(0) ? gi : T(0); }, "relu"));
  }, "relu");
}

template <class T> Variable<T> operator-(const Variable<T>& a) { return neg(a); }

template <class T>
Variable<T> clamp(const Variable<T>& a, T lo, T hi) {
  return detail::unary_op(a, [lo, hi](const Tensor<T>& x) { return clamp(x, lo, hi); },
                          [lo, hi](T x, T) { return (x >= lo && x <= hi) ? T(1) : T(0); }, "clamp");
}

// where(cond, a, b); cond is a plain tensor (no gradient flows to it).
template <class T>
Variable<T> where(const Tensor<T>& cond, const Variable<T>& a, const Variable<T>& b) {
  const Tensor<T> zero = Tensor<T>::scalar(T(0));
  return Variable<T>::from_op(where(cond, a.value(), b.value()), {a, b},
                              [cond, zero](const Tensor<T>& g, GradientSink<T>& s) {
                                if (s.needs(0)) s.add(0, where(cond, g, zero));
                                if (s.needs(1)) s.add(1, where(cond, zero, g));
                              }, "where");
}

// ---- reductions ----
namespace detail {
// Gradient of a reduction broadcast back over the reduced dims.
template <class T>
Tensor<T> unreduce(const Tensor<T>& g, const Shape& input_shape, const std::vector<int64_t>& dims, bool keepdim) {
  if (keepdim) return g.expand(input_shape);
  Tensor<T> gk = g;
  for (int64_t d : reduction_dims(input_shape, dims, "reduction backward")) gk = gk.unsqueeze(d);
  return gk.expand(input_shape);
}
}  // namespace detail

template <class T>
Variable<T> sum(const Variable<T>& a, const std::vector<int64_t>& dims = {}, bool keepdim = false) {
  const Shape in_shape = a.shape();
  return Variable<T>::from_op(sum(a.value(), dims, keepdim), {a},
                              [in_shape, dims, keepdim](const Tensor<T>& g, GradientSink<T>& s) {
                                s.add(0, detail::unreduce(g, in_shape, dims, keepdim));
                              }, "sum");
}

template <class T>
Variable<T> mean(const Variable<T>& a, const std::vector<int64_t>& dims = {}, bool keepdim = false) {
  const Shape in_shape = a.shape();
  int64_t count = 1;
  for (int64_t d : detail::reduction_dims(in_shape, dims, "mean")) count *= in_shape[d];
  return Variable<T>::from_op(mean(a.value(), dims, keepdim), {a},
                              [in_shape, dims, keepdim, count](const Tensor<T>& g, GradientSink<T>& s) {
                                s.add(0, detail::unreduce(mul_scalar(g, T(1) / static_cast<T>(count)), in_shape,
                                                          dims, keepdim));
                              }, "mean");
}

template <class T>
Variable<T> var(const Variable<T>& a, const std::vector<int64_t>& dims = {}, bool unbiased = true, bool keepdim = false) {
  const Tensor<T> x = a.value();
  int64_t count = 1;
  for (int64_t d : detail::reduction_dims(x.shape(), dims, "var")) count *= x.size(d);
  const Tensor<T> m = mean(x, dims, /*keepdim=*/true);
  return Variable<T>::from_op(var(x, dims, unbiased, keepdim), {a},
                              [x, m, dims, unbiased, keepdim, count](const Tensor<T>& g, GradientSink<T>& s) {
                                const T scale = T(2) / static_cast<T>(unbiased ? count - 1 : count);
                                const Tensor<T> ge = detail::unreduce(g, x.shape(), dims, keepdim);
                                s.add(0, ternary_map(ge, x, m, [scale](T gi, T xi, T mi) { return gi * scale * (xi - mi); },
                                                     "var backward"));
                              }, "var");
}

template <class T>
struct VariableIndices {
  Variable<T> values;
  Tensor<int64_t> indices;
};

namespace detail {
template <class T>
VariableIndices<T> arg_reduce_variable(const Variable<T>& a, int64_t dim, bool keepdim, ValuesIndices<T> r, const char* op) {
  const Shape in_shape = a.shape();
  dim = wrap_dim(dim, a.dim(), op);
  Tensor<int64_t> idx = keepdim ? r.indices : r.indices.unsqueeze(dim);
  Variable<T> v = Variable<T>::from_op(r.values, {a}, [in_shape, dim, idx, keepdim](const Tensor<T>& g, GradientSink<T>& s) {
    const Tensor<T> gk = keepdim ? g : g.unsqueeze(dim);
    s.add(0, scatter_add_zeros(in_shape, dim, idx, gk));
  }, op);
  return {v, r.indices};
}
}  // namespace detail

template <class T>
VariableIndices<T> max(const Variable<T>& a, int64_t dim, bool keepdim = false) {
  return detail::arg_reduce_variable(a, dim, keepdim, max(a.value(), dim, keepdim), "max");
}
template <class T>
VariableIndices<T> min(const Variable<T>& a, int64_t dim, bool keepdim = false) {
  return detail::arg_reduce_variable(a, dim, keepdim, min(a.value(), dim, keepdim), "min");
}

// ---- matmul ----
template <class T>
Variable<T> matmul(const Variable<T>& a, const Variable<T>& b) {
  const Tensor<T> av = a.value(), bv = b.value();
  FOREDIFF_CHECK(av.dim() >= 2 && bv.dim() >= 2, "matmul (autograd): operands need at least 2 dims, got ",
                 to_string(av.shape()), " and ", to_string(bv.shape()), "; unsqueeze vectors first");
  return Variable<T>::from_op(matmul(av, bv), {a, b}, [av, bv](const Tensor<T>& g, GradientSink<T>& s) {
    if (s.needs(0)) s.add(0, matmul(g, bv.transpose(-1, -2)));
    if (s.needs(1)) s.add(1, matmul(av.transpose(-1, -2), g));
  }, "matmul");
}

// ---- joining and indexing ----
template <class T>
Variable<T> concat(const std::vector<Variable<T>>& parts, int64_t dim) {
  std::vector<Tensor<T>> values;
  std::vector<int64_t> sizes;
  for (const auto& p : parts) values.push_back(p.value());
  Tensor<T> out = concat(values, dim);
  const int64_t d = wrap_dim(dim, out.dim(), "concat");
  for (const auto& p : parts) sizes.push_back(p.size(d));
  return Variable<T>::from_op(out, parts, [sizes, d](const Tensor<T>& g, GradientSink<T>& s) {
    int64_t at = 0;
    for (size_t i = 0; i < sizes.size(); ++i) {
      if (s.needs(i)) s.add(i, g.narrow(d, at, sizes[i]));
      at += sizes[i];
    }
  }, "concat");
}

template <class T>
Variable<T> stack(const std::vector<Variable<T>>& parts, int64_t dim) {
  FOREDIFF_CHECK(!parts.empty(), "stack: no tensors given");
  const int64_t d = wrap_dim(dim, parts[0].dim() + 1, "stack");
  std::vector<Variable<T>> expanded;
  for (const auto& p : parts) {
    FOREDIFF_CHECK(p.shape() == parts[0].shape(), "stack: shape ", to_string(p.shape()), " differs from ",
                   to_string(parts[0].shape()));
    expanded.push_back(unsqueeze(p, d));
  }
  return concat(expanded, d);
}

template <class T>
Variable<T> index_select(const Variable<T>& a, int64_t dim, const Tensor<int64_t>& index) {
  const Shape in_shape = a.shape();
  const int64_t d = wrap_dim(dim, a.dim(), "index_select");
  return Variable<T>::from_op(index_select(a.value(), d, index), {a}, [in_shape, d, index](const Tensor<T>& g, GradientSink<T>& s) {
    s.add(0, index_add_zeros(in_shape, d, index, g));
  }, "index_select");
}

template <class T>
Variable<T> gather(const Variable<T>& a, int64_t dim, const Tensor<int64_t>& index) {
  const Shape in_shape = a.shape();
  const int64_t d = wrap_dim(dim, a.dim(), "gather");
  return Variable<T>::from_op(gather(a.value(), d, index), {a}, [in_shape, d, index](const Tensor<T>& g, GradientSink<T>& s) {
    s.add(0, scatter_add_zeros(in_shape, d, index, g.contiguous()));
  }, "gather");
}

// ---- views (share the value's storage; backward maps the gradient back) ----
template <class T>
Variable<T> reshape(const Variable<T>& a, const Shape& shape) {
  const Shape in_shape = a.shape();
  return Variable<T>::from_op(a.value().reshape(shape), {a},
                              [in_shape](const Tensor<T>& g, GradientSink<T>& s) { s.add(0, g.reshape(in_shape)); },
                              "reshape");
}
template <class T>
Variable<T> transpose(const Variable<T>& a, int64_t d0, int64_t d1) {
  return Variable<T>::from_op(a.value().transpose(d0, d1), {a},
                              [d0, d1](const Tensor<T>& g, GradientSink<T>& s) { s.add(0, g.transpose(d0, d1)); },
                              "transpose");
}
template <class T>
Variable<T> permute(const Variable<T>& a, const Shape& dims) {
  Tensor<T> out = a.value().permute(dims);
  Shape inverse(dims.size());
  for (size_t i = 0; i < dims.size(); ++i) inverse[wrap_dim(dims[i], a.dim(), "permute")] = static_cast<int64_t>(i);
  return Variable<T>::from_op(out, {a}, [inverse](const Tensor<T>& g, GradientSink<T>& s) { s.add(0, g.permute(inverse)); },
                              "permute");
}
template <class T>
Variable<T> narrow(const Variable<T>& a, int64_t dim, int64_t start, int64_t length) {
  const Shape in_shape = a.shape();
  Tensor<T> out = a.value().narrow(dim, start, length);
  const int64_t d = wrap_dim(dim, a.dim(), "narrow");
  const int64_t s0 = start < 0 ? start + in_shape[d] : start;
  return Variable<T>::from_op(out, {a}, [in_shape, d, s0, length](const Tensor<T>& g, GradientSink<T>& s) {
    Tensor<T> full(in_shape);
    Tensor<T> part = full.narrow(d, s0, length);
    part.copy_(g);
    s.add(0, full);
  }, "narrow");
}
template <class T>
Variable<T> slice(const Variable<T>& a, int64_t dim, int64_t start, int64_t end, int64_t step = 1) {
  const Shape in_shape = a.shape();
  const int64_t d = wrap_dim(dim, a.dim(), "slice");
  return Variable<T>::from_op(a.value().slice(d, start, end, step), {a},
                              [in_shape, d, start, end, step](const Tensor<T>& g, GradientSink<T>& s) {
                                Tensor<T> full(in_shape);
                                Tensor<T> part = full.slice(d, start, end, step);
                                part.copy_(g);
                                s.add(0, full);
                              }, "slice");
}
template <class T>
Variable<T> unsqueeze(const Variable<T>& a, int64_t dim) {
  const Shape in_shape = a.shape();
  return Variable<T>::from_op(a.value().unsqueeze(dim), {a},
                              [in_shape](const Tensor<T>& g, GradientSink<T>& s) { s.add(0, g.reshape(in_shape)); },
                              "unsqueeze");
}
template <class T>
Variable<T> squeeze(const Variable<T>& a, int64_t dim) {
  const Shape in_shape = a.shape();
  return Variable<T>::from_op(a.value().squeeze(dim), {a},
                              [in_shape](const Tensor<T>& g, GradientSink<T>& s) { s.add(0, g.reshape(in_shape)); },
                              "squeeze");
}
// Broadcast view; the sink sums the gradient back to the input's shape.
template <class T>
Variable<T> expand(const Variable<T>& a, const Shape& shape) {
  return Variable<T>::from_op(a.value().expand(shape), {a},
                              [](const Tensor<T>& g, GradientSink<T>& s) { s.add(0, g); }, "expand");
}
template <class T>
Variable<T> contiguous(const Variable<T>& a) {
  if (a.value().is_contiguous()) return a;
  return Variable<T>::from_op(a.value().contiguous(), {a}, [](const Tensor<T>& g, GradientSink<T>& s) { s.add(0, g); },
                              "contiguous");
}

}  // namespace forediff
