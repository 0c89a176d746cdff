// Reductions over any set of dimensions (sum, mean, var, max/min with indices) and sum_to, which
// reduces a broadcast result back to an input's shape. The reduction order is fixed (sequential
// within fixed-size blocks, blocks combined in order), so results are identical for any thread count.
// Float sums accumulate in double.
#pragma once

#include <algorithm>
#include <cstdint>
#include <limits>
#include <type_traits>
#include <utility>
#include <vector>

#include "forediff/core/tensor.hpp"

namespace forediff {

template <class T>
using accumulate_t = std::conditional_t<std::is_same_v<T, float>, double, T>;

namespace detail {

// Normalised, sorted, unique list of reduced dims; empty `dims` means all dims.
inline std::vector<int64_t> reduction_dims(const Shape& shape, const std::vector<int64_t>& dims, const char* op) {
  const int64_t nd = static_cast<int64_t>(shape.size());
  std::vector<bool> mask(nd, dims.empty());
  for (int64_t d : dims) mask[wrap_dim(d, nd, op)] = true;
  std::vector<int64_t> out;
  for (int64_t d = 0; d < nd; ++d)
    if (mask[d]) out.push_back(d);
  return out;
}

// Moves the reduced dims to the end and makes the data contiguous: result is [outer, inner] with
// each row the elements reduced into one output. Also returns the output shape (keepdim or not).
template <class T>
std::pair<Tensor<T>, Shape> reduction_layout(const Tensor<T>& a, const std::vector<int64_t>& rdims, bool keepdim) {
  const int64_t nd = a.dim();
  std::vector<bool> reduced(nd, false);
  for (int64_t d : rdims) reduced[d] = true;
  Shape perm, out_shape;
  int64_t outer = 1, inner = 1;
  for (int64_t d = 0; d < nd; ++d) {
    if (!reduced[d]) {
      perm.push_back(d);
      out_shape.push_back(a.size(d));
      outer *= a.size(d);
    } else if (keepdim) {
      out_shape.push_back(1);
    }
  }
  for (int64_t d : rdims) {
    perm.push_back(d);
    inner *= a.size(d);
  }
  Tensor<T> rows = a.permute(perm).contiguous().reshape({outer, inner});
  return {rows, out_shape};
}

inline constexpr int64_t kReduceBlock = 8192;

// Sum of n contiguous values in a fixed order: blocks of kReduceBlock summed sequentially, then the
// block sums added in order. With parallel = true the blocks run on several threads.
template <class T>
accumulate_t<T> fixed_order_sum(const T* x, int64_t n, bool parallel) {
  using A = accumulate_t<T>;
  const int64_t nblocks = (n + kReduceBlock - 1) / kReduceBlock;
  if (nblocks <= 1) {
    A s = 0;
    for (int64_t i = 0; i < n; ++i) s += static_cast<A>(x[i]);
    return s;
  }
  std::vector<A> partial(nblocks, A(0));
  auto body = [&](int64_t b0, int64_t b1) {
    for (int64_t b = b0; b < b1; ++b) {
      A s = 0;
      const int64_t end = std::min(n, (b + 1) * kReduceBlock);
      for (int64_t i = b * kReduceBlock; i < end; ++i) s += static_cast<A>(x[i]);
      partial[b] = s;
    }
  };
  if (parallel) parallel_for_chunks(nblocks, 1, body, static_cast<double>(n)); else body(0, nblocks);
  A s = 0;
  for (A p : partial) s += p;
  return s;
}

// Applies row_fn(row_pointer, inner) -> value to each row of the [outer, inner] layout.
template <class T, class R, class F>
Tensor<R> reduce_rows(const Tensor<T>& rows, const Shape& out_shape, F row_fn) {
  const int64_t outer = rows.size(0), inner = rows.size(1);
  Tensor<R> out(out_shape);
  R* o = out.data();
  const T* x = rows.data();
  parallel_for_chunks(outer, std::max<int64_t>(1, 16384 / std::max<int64_t>(1, inner)),
                      [&](int64_t b, int64_t e) {
                        for (int64_t r = b; r < e; ++r) o[r] = row_fn(x + r * inner, inner, outer == 1);
                      }, static_cast<double>(outer) * static_cast<double>(inner));
  return out;
}

}  // namespace detail

// Sum over `dims` (all when empty).
template <class T>
Tensor<T> sum(const Tensor<T>& a, const std::vector<int64_t>& dims = {}, bool keepdim = false) {
  const auto rdims = detail::reduction_dims(a.shape(), dims, "sum");
  auto [rows, out_shape] = detail::reduction_layout(a, rdims, keepdim);
  return detail::reduce_rows<T, T>(rows, out_shape, [](const T* x, int64_t n, bool single) {
    return static_cast<T>(detail::fixed_order_sum(x, n, single));
  });
}

template <class T>
Tensor<T> mean(const Tensor<T>& a, const std::vector<int64_t>& dims = {}, bool keepdim = false) {
  const auto rdims = detail::reduction_dims(a.shape(), dims, "mean");
  auto [rows, out_shape] = detail::reduction_layout(a, rdims, keepdim);
  return detail::reduce_rows<T, T>(rows, out_shape, [](const T* x, int64_t n, bool single) {
    return static_cast<T>(detail::fixed_order_sum(x, n, single) / static_cast<accumulate_t<T>>(n));
  });
}

// Variance over `dims`; unbiased (divides by n-1) by default, as torch.var.
template <class T>
Tensor<T> var(const Tensor<T>& a, const std::vector<int64_t>& dims = {}, bool unbiased = true, bool keepdim = false) {
  const auto rdims = detail::reduction_dims(a.shape(), dims, "var");
  auto [rows, out_shape] = detail::reduction_layout(a, rdims, keepdim);
  return detail::reduce_rows<T, T>(rows, out_shape, [unbiased](const T* x, int64_t n, bool single) {
    using A = accumulate_t<T>;
    const A m = detail::fixed_order_sum(x, n, single) / static_cast<A>(n);
    A ss = 0;
    for (int64_t i = 0; i < n; ++i) ss += (static_cast<A>(x[i]) - m) * (static_cast<A>(x[i]) - m);
    const int64_t denom = unbiased ? n - 1 : n;
    return denom > 0 ? static_cast<T>(ss / static_cast<A>(denom)) : std::numeric_limits<T>::quiet_NaN();
  });
}

template <class T>
struct ValuesIndices {
  Tensor<T> values;
  Tensor<int64_t> indices;
};

namespace detail {
template <class T, class Better>
ValuesIndices<T> arg_reduce(const Tensor<T>& a, int64_t dim, bool keepdim, const char* op, Better better) {
  dim = wrap_dim(dim, a.dim(), op);
  FOREDIFF_CHECK(a.size(dim) > 0, op, ": dimension ", dim, " of shape ", to_string(a.shape()), " is empty");
  if (a.is_contiguous() && dim + 1 < a.dim()) {
    // Contiguous [P, D, Q] with D the reduced dim: scan D in order with Q running bests side by side,
    // without moving the dim last (a full copy of the input). Same rule per (p, q) as below.
    const int64_t D = a.size(dim);
    int64_t P = 1, Q = 1;
    for (int64_t d = 0; d < dim; ++d) P *= a.size(d);
    for (int64_t d = dim + 1; d < a.dim(); ++d) Q *= a.size(d);
    Shape out_shape = a.shape();
    if (keepdim) out_shape[static_cast<size_t>(dim)] = 1;
    else out_shape.erase(out_shape.begin() + dim);
    ValuesIndices<T> r{Tensor<T>(out_shape), Tensor<int64_t>(out_shape)};
    const T* x = a.data();
    T* vals = r.values.data();
    int64_t* idx = r.indices.data();
    // Indices are tracked as int32 while scanning when D allows (same width as float: the loop vectorises).
    using I = std::conditional_t<sizeof(T) == 4, int32_t, int64_t>;
    const bool narrow = D <= static_cast<int64_t>(std::numeric_limits<I>::max());
    parallel_for_chunks(P, 1, [&](int64_t p0, int64_t p1) {
      std::vector<I> bi_narrow(narrow ? static_cast<size_t>(Q) : 0);
      for (int64_t p = p0; p < p1; ++p) {
        T* bv = vals + p * Q;
        int64_t* bi = idx + p * Q;
        const T* base = x + p * D * Q;
        std::copy(base, base + Q, bv);
        std::fill(bi, bi + Q, int64_t(0));
        auto scan = [&](auto* bidx) {
          using J = std::remove_pointer_t<decltype(bidx)>;
          for (int64_t i = 1; i < D; ++i) {
            const T* row = base + i * Q;
            const J ii = static_cast<J>(i);
            for (int64_t q = 0; q < Q; ++q) {
              const T v = row[q], b = bv[q];
              const bool take = !(b != b) && ((v != v) || better(v, b));  // x != x: NaN, branch-free
              bv[q] = take ? v : b;
              bidx[q] = take ? ii : bidx[q];
            }
          }
        };
        if (narrow) {
          std::fill(bi_narrow.begin(), bi_narrow.end(), I(0));
          scan(bi_narrow.data());
          for (int64_t q = 0; q < Q; ++q) bi[q] = static_cast<int64_t>(bi_narrow[static_cast<size_t>(q)]);
        } else {
          scan(bi);
        }
      }
    }, static_cast<double>(a.numel()));
    return r;
  }
  auto [rows, out_shape] = reduction_layout(a, {dim}, keepdim);
  const int64_t outer = rows.size(0), inner = rows.size(1);
  ValuesIndices<T> r{Tensor<T>(out_shape), Tensor<int64_t>(out_shape)};
  const T* x = rows.data();
  for (int64_t row = 0; row < outer; ++row) {
    const T* p = x + row * inner;
    int64_t best = 0;
    for (int64_t i = 1; i < inner; ++i) {
      if (std::isnan(p[best])) break;  // NaN propagates, as in PyTorch
      if (std::isnan(p[i]) || better(p[i], p[best])) best = i;
    }
    r.values.data()[row] = p[best];
    r.indices.data()[row] = best;
  }
  return r;
}
}  // namespace detail

// Maximum along dim with the index of its first occurrence (PyTorch's tie rule).
template <class T>
ValuesIndices<T> max(const Tensor<T>& a, int64_t dim, bool keepdim = false) {
  return detail::arg_reduce(a, dim, keepdim, "max", [](T x, T y) { return x > y; });
}
template <class T>
ValuesIndices<T> min(const Tensor<T>& a, int64_t dim, bool keepdim = false) {
  return detail::arg_reduce(a, dim, keepdim, "min", [](T x, T y) { return x < y; });
}

// Reduces a broadcast tensor back to `shape` by summing the broadcast dimensions.
template <class T>
Tensor<T> sum_to(const Tensor<T>& a, const Shape& shape) {
  if (a.shape() == shape) return a;
  const int64_t lead = a.dim() - static_cast<int64_t>(shape.size());
  FOREDIFF_CHECK(lead >= 0, "sum_to: cannot reduce shape ", to_string(a.shape()), " to ", to_string(shape));
  std::vector<int64_t> dims;
  for (int64_t d = 0; d < a.dim(); ++d) {
    if (d < lead) {
      dims.push_back(d);
    } else if (shape[d - lead] == 1 && a.size(d) != 1) {
      dims.push_back(d);
    } else {
      FOREDIFF_CHECK(shape[d - lead] == a.size(d), "sum_to: cannot reduce shape ", to_string(a.shape()), " to ",
                     to_string(shape));
    }
  }
  if (dims.empty()) return a.reshape(shape);
  return sum(a, dims, /*keepdim=*/true).reshape(shape);
}

}  // namespace forediff
