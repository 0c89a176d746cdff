// Strided traversal of N-d index spaces: the one loop every elementwise kernel and copy is built on.
// The innermost dimension is walked with plain pointer strides; outer dimensions by a counter.
#pragma once

#include <array>
#include <cstdint>
#include <vector>

#include "forediff/core/shape.hpp"
#include "forediff/core/threading.hpp"

namespace forediff::detail {

// Calls body(offsets) for every index of `shape` in row-major order, where offsets[k] is the element
// offset of that index in operand k (strides[k] are its strides, 0 for broadcast dims). The outer
// (all but last) index space is split into fixed chunks across threads; body must only write the
// element of its own index.
template <size_t K, class F>
void for_each_strided(const Shape& shape, const std::array<const Shape*, K>& strides, F&& body,
                      bool parallel = true) {
  const int64_t ndim = static_cast<int64_t>(shape.size());
  const int64_t total = shape_numel(shape);
  if (total == 0) return;
  if (ndim == 0) {
    std::array<int64_t, K> offsets{};
    body(offsets);
    return;
  }
  const int64_t inner = shape[ndim - 1];
  const int64_t outer = total / inner;
  std::array<int64_t, K> inner_stride;
  for (size_t k = 0; k < K; ++k) inner_stride[k] = (*strides[k])[ndim - 1];

  auto run_rows = [&](int64_t row_begin, int64_t row_end) {
    // Decompose row_begin into an index over the outer dims.
    std::vector<int64_t> index(ndim > 1 ? ndim - 1 : 1, 0);
    int64_t r = row_begin;
    for (int64_t d = ndim - 2; d >= 0; --d) {
      index[d] = r % shape[d];
      r /= shape[d];
    }
    std::array<int64_t, K> base{};
    for (size_t k = 0; k < K; ++k)
      for (int64_t d = 0; d + 1 < ndim; ++d) base[k] += index[d] * (*strides[k])[d];
    for (int64_t row = row_begin; row < row_end; ++row) {
      std::array<int64_t, K> offsets = base;
      for (int64_t i = 0; i < inner; ++i) {
        body(offsets);
        for (size_t k = 0; k < K; ++k) offsets[k] += inner_stride[k];
      }
      // Advance the outer counter.
      for (int64_t d = ndim - 2; d >= 0; --d) {
        ++index[d];
        for (size_t k = 0; k < K; ++k) base[k] += (*strides[k])[d];
        if (index[d] < shape[d]) break;
        for (size_t k = 0; k < K; ++k) base[k] -= shape[d] * (*strides[k])[d];
        index[d] = 0;
      }
    }
  };
  if (!parallel || total < 32768) {
    run_rows(0, outer);
  } else {
    const int64_t rows_per_chunk = std::max<int64_t>(1, 16384 / inner);
    parallel_for_chunks(outer, rows_per_chunk, run_rows);
  }
}

}  // namespace forediff::detail
