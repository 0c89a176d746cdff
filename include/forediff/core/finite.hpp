// check_finite: refuses a tensor holding NaN or an infinity, naming the first such element. Applied where
// values cross a trust boundary: weights as they are loaded, observations as they are read, actions
// before they are written or executed.
#pragma once

#include <cmath>
#include <cstdint>
#include <string>

#include "forediff/core/error.hpp"
#include "forediff/core/tensor.hpp"

namespace forediff {

// Throws "<what> holds a non-finite value (nan) at flat index i (shape [...])" for the first NaN or
// infinity in `t`; an undefined tensor passes.
template <class T>
void check_finite(const Tensor<T>& t, const std::string& what) {
  if (!t.defined()) return;
  const Tensor<T> c = t.contiguous();
  const T* p = c.data();
  for (int64_t i = 0; i < c.numel(); ++i)
    if (!std::isfinite(static_cast<double>(p[i])))
      fail(what, " holds a non-finite value (", static_cast<double>(p[i]), ") at flat index ", i, " (shape ",
           to_string(c.shape()), ")");
}

}  // namespace forediff
