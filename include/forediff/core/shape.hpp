// Shape and stride arithmetic shared by every tensor operation: element counts, row-major strides,
// dimension wrapping and NumPy/PyTorch broadcasting rules.
#pragma once

#include <cstdint>
#include <limits>
#include <string>
#include <vector>

#include "forediff/core/error.hpp"

namespace forediff {

using Shape = std::vector<int64_t>;

inline std::string to_string(const Shape& shape) {
  std::string s = "[";
  for (size_t i = 0; i < shape.size(); ++i) {
    if (i) s += ", ";
    s += std::to_string(shape[i]);
  }
  return s + "]";
}

// Number of elements; throws on negative sizes and on shapes int64 cannot index (untrusted shapes from
// files). A shape is indexable when the product of its sizes, zeros counted as one, fits int64: that
// product bounds every stride (contiguous_strides), so a zero-element shape such as [0, 2^33, 2^33] is
// refused too, rather than given strides that overflow.
inline int64_t shape_numel(const Shape& shape) {
  int64_t n = 1;
  int64_t extent = 1;
  for (int64_t d : shape) {
    FOREDIFF_CHECK(d >= 0, "shape ", to_string(shape), " has a negative size");
    if (__builtin_mul_overflow(extent, d > 0 ? d : 1, &extent))
      fail("shape ", to_string(shape), " overflows int64: it has more elements than int64 can index");
    n *= d;
  }
  return n;
}

// Row-major strides of a shape that shape_numel accepts.
inline Shape contiguous_strides(const Shape& shape) {
  Shape strides(shape.size());
  int64_t s = 1;
  for (size_t i = shape.size(); i-- > 0;) {
    strides[i] = s;
    s *= shape[i] > 0 ? shape[i] : 1;
  }
  return strides;
}

// Maps a possibly negative dimension index into [0, ndim); `op` names the caller in the error.
inline int64_t wrap_dim(int64_t dim, int64_t ndim, const char* op) {
  int64_t d = dim < 0 ? dim + ndim : dim;
  FOREDIFF_CHECK(d >= 0 && d < ndim, op, ": dimension ", dim, " is out of range for a tensor with ",
                 ndim, " dimensions");
  return d;
}

// Broadcast shape of a and b (NumPy rules: align trailing dims; sizes equal or one of them 1).
inline Shape broadcast_shapes(const Shape& a, const Shape& b, const char* op) {
  size_t n = std::max(a.size(), b.size());
  Shape out(n);
  for (size_t i = 0; i < n; ++i) {
    int64_t da = i < n - a.size() ? 1 : a[i - (n - a.size())];
    int64_t db = i < n - b.size() ? 1 : b[i - (n - b.size())];
    if (da != db && da != 1 && db != 1)
      fail(op, ": shapes ", to_string(a), " and ", to_string(b), " cannot be broadcast together");
    out[i] = (da == 1) ? db : da;
  }
  return out;
}

}  // namespace forediff
