// Camera images brought to an image policy's input size. DP3's MetaWorld zarrs and renderer give 128 x 128
// colour images, robomimic's encoder takes 84 x 84 (cropped to 76 x 76 inside it): a dataset's images are
// resized once, when it is loaded, and an evaluation's rendered frames each as they arrive, by the same
// function, so the policy sees the same pixels in training and in closed loop.
#pragma once

#include <cmath>
#include <cstdint>
#include <string>

#include "forediff/core/error.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/ops/pool2d.hpp"

namespace forediff {
namespace vision {

// uint8 images [N, H, W, C] (rows as stored) at out_h x out_w: unchanged where the size already matches,
// else each output pixel the mean of its area bin, torch's interpolate(mode="area") (adaptive average
// pooling: bin i of L -> n reads [floor(i L / n), ceil((i + 1) L / n))), rounded half up to an integer.
inline Tensor<uint8_t> resize_images_area(const Tensor<uint8_t>& hwc, int64_t out_h, int64_t out_w,
                                          const std::string& what = "images") {
  FOREDIFF_CHECK(hwc.defined() && hwc.dim() == 4 && hwc.size(1) > 0 && hwc.size(2) > 0 && hwc.size(3) > 0,
                 what, ": expected uint8 images [N, H, W, C], got ",
                 hwc.defined() ? to_string(hwc.shape()) : std::string("undefined"));
  FOREDIFF_CHECK(out_h > 0 && out_w > 0, what, ": the output size must be positive, got ", out_h, " x ",
                 out_w);
  const int64_t N = hwc.size(0), H = hwc.size(1), W = hwc.size(2), C = hwc.size(3);
  if (H == out_h && W == out_w) return hwc.contiguous();
  const Tensor<uint8_t> src = hwc.contiguous();
  Tensor<uint8_t> out = Tensor<uint8_t>::uninitialized({N, out_h, out_w, C});
  // A few frames at a time in double, so that a whole dataset never exists as floating point.
  constexpr int64_t kFramesPerPass = 32;
  for (int64_t f0 = 0; f0 < N; f0 += kFramesPerPass) {
    const int64_t n = std::min(kFramesPerPass, N - f0);
    Tensor<double> planes = Tensor<double>::uninitialized({n, C, H, W});
    const uint8_t* s = src.data() + f0 * H * W * C;
    for (int64_t i = 0; i < n; ++i)
      for (int64_t y = 0; y < H; ++y)
        for (int64_t x = 0; x < W; ++x)
          for (int64_t c = 0; c < C; ++c)
            planes.data()[((i * C + c) * H + y) * W + x] = s[((i * H + y) * W + x) * C + c];
    const Tensor<double> pooled = adaptive_avg_pool2d(planes, out_h, out_w);
    uint8_t* d = out.data() + f0 * out_h * out_w * C;
    for (int64_t i = 0; i < n; ++i)
      for (int64_t y = 0; y < out_h; ++y)
        for (int64_t x = 0; x < out_w; ++x)
          for (int64_t c = 0; c < C; ++c)
            d[((i * out_h + y) * out_w + x) * C + c] =
                static_cast<uint8_t>(std::floor(pooled.data()[((i * C + c) * out_h + y) * out_w + x] + 0.5));
  }
  return out;
}

}  // namespace vision
}  // namespace forediff
