// Image crops on plain tensors [B, C, H, W]: a crop of one (top, left) offset per batch element and its
// backward, and the offsets of the two crops image policies use: torchvision's centre crop
// (offset round((L - l) / 2), ties to even, as Python's round) and robomimic's random crop
// (offset floor(u * (L - l)) for u uniform in [0, 1), one draw per image, rows first).
#pragma once

#include <cstring>
#include <vector>

#include "forediff/core/rng.hpp"
#include "forediff/core/tensor.hpp"

namespace forediff {

struct CropOffset {
  int64_t top = 0, left = 0;
};

// torchvision.transforms.functional.center_crop's offset along one axis of length L cropped to l.
inline int64_t center_crop_offset(int64_t L, int64_t l) {
  FOREDIFF_CHECK(l > 0 && l <= L, "center_crop: crop size ", l, " must be in [1, ", L, "]");
  const int64_t d = L - l, half = d / 2;
  // d / 2 is a tie exactly when d is odd; round half to even then.
  return (d % 2 == 1 && half % 2 == 1) ? half + 1 : half;
}

// robomimic's sample_random_image_crops: per image, top = floor((H - h) * u), left = floor((W - w) * u')
// with u, u' uniform in [0, 1) drawn from gen (all tops first, then all lefts, as robomimic draws them in
// two tensors). The last offset H - h itself is never drawn, as upstream.
inline std::vector<CropOffset> random_crop_offsets(int64_t batch, int64_t H, int64_t W, int64_t h, int64_t w,
                                                   Generator& gen) {
  FOREDIFF_CHECK(h > 0 && h <= H && w > 0 && w <= W, "random_crop: crop ", h, " x ", w,
                 " must fit in the image ", H, " x ", W);
  std::vector<CropOffset> out(static_cast<size_t>(batch));
  for (auto& o : out) o.top = static_cast<int64_t>(static_cast<double>(H - h) * gen.uniform_double());
  for (auto& o : out) o.left = static_cast<int64_t>(static_cast<double>(W - w) * gen.uniform_double());
  return out;
}

template <class T>
void check_crop_args(const Tensor<T>& x, const std::vector<CropOffset>& offsets, int64_t h, int64_t w) {
  const char* op = "crop2d";
  FOREDIFF_CHECK(x.defined() && x.dim() == 4, op, ": input must be [batch, channels, height, width], got ",
                 x.defined() ? to_string(x.shape()) : std::string("undefined"));
  FOREDIFF_CHECK(static_cast<int64_t>(offsets.size()) == x.size(0), op, ": ", offsets.size(),
                 " offsets for a batch of ", x.size(0));
  FOREDIFF_CHECK(h > 0 && w > 0, op, ": crop size must be positive, got ", h, " x ", w);
  for (size_t i = 0; i < offsets.size(); ++i)
    FOREDIFF_CHECK(offsets[i].top >= 0 && offsets[i].left >= 0 && offsets[i].top + h <= x.size(2) &&
                       offsets[i].left + w <= x.size(3),
                   op, ": crop ", h, " x ", w, " at (", offsets[i].top, ", ", offsets[i].left, ") of image ",
                   i, " leaves the input ", to_string(x.shape()));
}

// out[b, c, i, j] = x[b, c, top_b + i, left_b + j]: [B, C, h, w].
template <class T>
Tensor<T> crop2d(const Tensor<T>& x, const std::vector<CropOffset>& offsets, int64_t h, int64_t w) {
  check_crop_args(x, offsets, h, w);
  const int64_t B = x.size(0), C = x.size(1), H = x.size(2), W = x.size(3);
  const Tensor<T> xc = x.contiguous();
  Tensor<T> out = Tensor<T>::uninitialized({B, C, h, w});
  const T* xp = xc.data();
  T* yp = out.data();
  parallel_for_chunks(
      B * C, 16,
      [&](int64_t p0, int64_t p1) {
        for (int64_t p = p0; p < p1; ++p) {
          const CropOffset& o = offsets[static_cast<size_t>(p / C)];
          for (int64_t i = 0; i < h; ++i)
            std::memcpy(yp + (p * h + i) * w, xp + (p * H + o.top + i) * W + o.left,
                        static_cast<size_t>(w) * sizeof(T));
        }
      },
      static_cast<double>(out.numel()));
  return out;
}

// Gradient of crop2d: the cotangent placed back at the crop, zero elsewhere.
template <class T>
Tensor<T> crop2d_backward(const Tensor<T>& g, const std::vector<CropOffset>& offsets, const Shape& x_shape) {
  const int64_t B = x_shape[0], C = x_shape[1], H = x_shape[2], W = x_shape[3], h = g.size(2), w = g.size(3);
  const Tensor<T> gc = g.contiguous();
  Tensor<T> dx(x_shape);
  const T* gp = gc.data();
  T* dp = dx.data();
  parallel_for_chunks(
      B * C, 16,
      [&](int64_t p0, int64_t p1) {
        for (int64_t p = p0; p < p1; ++p) {
          const CropOffset& o = offsets[static_cast<size_t>(p / C)];
          for (int64_t i = 0; i < h; ++i)
            std::memcpy(dp + (p * H + o.top + i) * W + o.left, gp + (p * h + i) * w,
                        static_cast<size_t>(w) * sizeof(T));
        }
      },
      static_cast<double>(g.numel()));
  return dx;
}

}  // namespace forediff
