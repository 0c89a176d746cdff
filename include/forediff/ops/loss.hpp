// Loss kernels on plain tensors: mse_loss with PyTorch's reductions ("mean", "sum", "none"). The inputs
// broadcast against each other (as torch does, with its warning); sums run in double for float, in a
// fixed order.
#pragma once

#include <string>

#include "forediff/core/tensor.hpp"
#include "forediff/ops/elementwise.hpp"
#include "forediff/ops/reduce.hpp"

namespace forediff {

enum class Reduction { None, Mean, Sum };

inline Reduction parse_reduction(const std::string& name, const char* op) {
  if (name == "mean") return Reduction::Mean;
  if (name == "sum") return Reduction::Sum;
  if (name == "none") return Reduction::None;
  fail(op, ": reduction must be \"mean\", \"sum\" or \"none\", got \"", name, "\"");
}

// Reduces the elementwise loss values per `r`: a 0-dim tensor for Mean/Sum, the values for None.
template <class T>
Tensor<T> reduce_loss(const Tensor<T>& values, Reduction r) {
  if (r == Reduction::None) return values;
  const Tensor<T> c = values.contiguous();
  const accumulate_t<T> s = detail::fixed_order_sum(c.data(), c.numel(), /*parallel=*/true);
  if (r == Reduction::Sum) return Tensor<T>::scalar(static_cast<T>(s));
  return Tensor<T>::scalar(static_cast<T>(s / static_cast<accumulate_t<T>>(c.numel())));
}

// mean / sum / elementwise of (a - b)^2 over the broadcast shape of a and b.
template <class T>
Tensor<T> mse_loss(const Tensor<T>& a, const Tensor<T>& b, Reduction r = Reduction::Mean) {
  FOREDIFF_CHECK(a.defined() && b.defined(), "mse_loss: input and target must be defined");
  return reduce_loss(binary_map(a, b, [](T x, T y) { return (x - y) * (x - y); }, "mse_loss"), r);
}

template <class T>
Tensor<T> mse_loss(const Tensor<T>& a, const Tensor<T>& b, const std::string& reduction) {
  return mse_loss(a, b, parse_reduction(reduction, "mse_loss"));
}

}  // namespace forediff
