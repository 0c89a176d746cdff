// Checked int64 arithmetic for sizes that come from files and configs (shapes, strides, chunk grids,
// config sums): a result that int64 cannot hold is an error naming `what`, never a wrapped value or
// undefined behaviour. `what` is any streamable description (a string literal costs no allocation, so
// the helpers suit paths that must not allocate, such as a planned policy's predict).
#pragma once

#include <cstdint>

#include "forediff/core/error.hpp"

namespace forediff {

// The largest value a size field of a config may hold (a width, a length, a step count): far above any
// policy's, and small enough that the sums and products a model forms from a few such fields stay well
// inside int64.
inline constexpr int64_t kMaxConfigSize = int64_t{1} << 24;

// Refuses a config size above kMaxConfigSize; `key` names the field ("config.horizon").
template <class Key>
void check_config_size(int64_t value, const Key& key) {
  FOREDIFF_CHECK(value <= kMaxConfigSize, key, ": ", value, " is larger than the limit of ", kMaxConfigSize,
                 " for a size in a config");
}

template <class What>
int64_t checked_add(int64_t a, int64_t b, const What& what) {
  int64_t out;
  if (__builtin_add_overflow(a, b, &out)) fail(what, ": ", a, " + ", b, " overflows int64");
  return out;
}

template <class What>
int64_t checked_sub(int64_t a, int64_t b, const What& what) {
  int64_t out;
  if (__builtin_sub_overflow(a, b, &out)) fail(what, ": ", a, " - ", b, " overflows int64");
  return out;
}

template <class What>
int64_t checked_mul(int64_t a, int64_t b, const What& what) {
  int64_t out;
  if (__builtin_mul_overflow(a, b, &out)) fail(what, ": ", a, " * ", b, " overflows int64");
  return out;
}

// ceil(a / b) for a >= 0 and b > 0, without forming a + b - 1.
template <class What>
int64_t ceil_div(int64_t a, int64_t b, const What& what) {
  FOREDIFF_CHECK(a >= 0 && b > 0, what, ": ceil_div needs a >= 0 and b > 0, got ", a, " and ", b);
  return a / b + (a % b != 0 ? 1 : 0);
}

// 2^n for 0 <= n < 63.
template <class What>
int64_t checked_pow2(int64_t n, const What& what) {
  FOREDIFF_CHECK(n >= 0 && n < 63, what, ": 2^", n, " does not fit int64");
  return int64_t{1} << n;
}

}  // namespace forediff
