// Image crops on plain tensors [B, C, H, W]: a crop of one (top, left) offset per batch element and its
// backward, and the offsets of the two crops image policies use: torchvision's centre crop
// (offset round((L - l) / 2), ties to even, as Python's round) and robomimic's random crop
// (offset floor(u * (L - l)) for u uniform in [0, 1), one draw per image, rows first).
#pragma once

#include <cstring>
#include <vector>

#include "forediff/core/rng.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/ops/image_planes.hpp"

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
  detail::check_image_batch(x, op);
  FOREDIFF_CHECK(static_cast<int64_t>(offsets.size()) == x.size(0), op, ": ", offsets.size(),
                 " offsets for a batch of ", x.size(0));
  FOREDIFF_CHECK(h > 0 && w > 0, op, ": crop size must be positive, got ", h, " x ", w);
  for (size_t i = 0; i < offsets.size(); ++i)
    FOREDIFF_CHECK(offsets[i].top >= 0 && offsets[i].left >= 0 && offsets[i].top + h <= x.size(2) &&
                       offsets[i].left + w <= x.size(3),
                   op, ": crop ", h, " x ", w, " at (", offsets[i].top, ", ", offsets[i].left, ") of image ", i,
                   " leaves the input ", to_string(x.shape()));
}

namespace detail {
// Copies each plane's crop rows between the image [B, C, H, W] and the crops [B, C, h, w]: into the crops,
// or (to_image) back into the image (whose other elements are left as they are).
template <class T>
void copy_crops(const Shape& image_shape, const std::vector<CropOffset>& offsets, int64_t h, int64_t w, bool to_image,
                const T* from, T* to) {
  const int64_t C = image_shape[1], H = image_shape[2], W = image_shape[3];
  for_each_plane(image_shape[0] * C, static_cast<double>(image_shape[0] * C * h * w), [&](int64_t p) {
    const CropOffset& o = offsets[static_cast<size_t>(p / C)];
    for (int64_t i = 0; i < h; ++i) {
      const int64_t image_at = (p * H + o.top + i) * W + o.left, crop_at = (p * h + i) * w;
      std::memcpy(to + (to_image ? image_at : crop_at), from + (to_image ? crop_at : image_at),
                  static_cast<size_t>(w) * sizeof(T));
    }
  });
}
}  // namespace detail

// out[b, c, i, j] = x[b, c, top_b + i, left_b + j]: [B, C, h, w].
template <class T>
Tensor<T> crop2d(const Tensor<T>& x, const std::vector<CropOffset>& offsets, int64_t h, int64_t w) {
  check_crop_args(x, offsets, h, w);
  const Tensor<T> xc = x.contiguous();
  Tensor<T> out = Tensor<T>::uninitialized({x.size(0), x.size(1), h, w});
  detail::copy_crops(x.shape(), offsets, h, w, /*to_image=*/false, xc.data(), out.data());
  return out;
}

// Gradient of crop2d: the cotangent placed back at the crop, zero elsewhere.
template <class T>
Tensor<T> crop2d_backward(const Tensor<T>& g, const std::vector<CropOffset>& offsets, const Shape& x_shape) {
  const Tensor<T> gc = g.contiguous();
  Tensor<T> dx(x_shape);
  detail::copy_crops(x_shape, offsets, g.size(2), g.size(3), /*to_image=*/true, gc.data(), dx.data());
  return dx;
}

}  // namespace forediff
