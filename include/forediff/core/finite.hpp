// check_finite: refuses a tensor holding NaN or an infinity, naming the first such element. Applied where
// values cross a trust boundary: weights as they are loaded, observations as they are read, actions
// before they are written or executed.
#pragma once

#include <cmath>
#include <cstdint>
#include <string>
#include <string_view>

#include "forediff/core/error.hpp"
#include "forediff/core/tensor.hpp"

namespace forediff {

// Throws "<what> holds a non-finite value (nan) at flat index i (shape [...])" for the first NaN or
// infinity in `t`; an undefined tensor passes. Allocates nothing for a contiguous tensor that passes
// (it guards control loops' actions).
template <class T>
void check_finite(const Tensor<T>& t, std::string_view what) {
  if (!t.defined()) return;
  if (!t.is_contiguous()) return check_finite(t.contiguous(), what);
  const T* p = t.data();
  for (int64_t i = 0; i < t.numel(); ++i)
    if (!std::isfinite(static_cast<double>(p[i])))
      fail(what, " holds a non-finite value (", static_cast<double>(p[i]), ") at flat index ", i, " (shape ",
           to_string(t.shape()), ")");
}

}  // namespace forediff
