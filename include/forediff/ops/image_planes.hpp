// The [batch, channels, height, width] layout the image kernels share: its shape check, and a parallel
// loop over the (batch, channel) planes, one plane per item in fixed chunks (so results do not depend on
// the thread count).
#pragma once

#include <string>

#include "forediff/core/tensor.hpp"

namespace forediff::detail {

template <class T>
void check_image_batch(const Tensor<T>& x, const char* op, const char* what = "input") {
  FOREDIFF_CHECK(x.defined() && x.dim() == 4, op, ": ", what,
                 " must be [batch, channels, height, width], got ",
                 x.defined() ? to_string(x.shape()) : std::string("undefined"));
}

// body(p) for every plane p in [0, planes); `work` is the whole loop's cost (see parallel_for_chunks).
template <class F>
void for_each_plane(int64_t planes, double work, F&& body) {
  parallel_for_each(planes, 4, std::forward<F>(body), work);
}

}  // namespace forediff::detail
