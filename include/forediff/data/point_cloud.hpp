// Point-cloud preprocessing as DP3 does it before a cloud reaches the encoder: farthest point sampling
// on xyz (DP3's point_cloud_sampling with pytorch3d's sample_farthest_points) and an axis-aligned box
// crop. Clouds are [N, C] with xyz in channels 0..2 (C >= 3; DP3 uses xyz + rgb, C = 6).
#pragma once

#include <array>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/data/farthest_point_sampler.hpp"

namespace forediff {

namespace detail {
template <class T>
void check_cloud(const Tensor<T>& cloud, const char* op) {
  FOREDIFF_CHECK(cloud.defined() && cloud.dim() == 2 && cloud.size(1) >= 3, op,
                 ": cloud must be [N, C] with C >= 3 (xyz first), got shape ",
                 to_string(cloud.defined() ? cloud.shape() : Shape{}));
}
}  // namespace detail

// Indices of k points chosen by farthest point sampling on xyz (FarthestPointSampler), starting at
// index 0; returned in selection order. Needs 1 <= k <= N.
template <class T>
std::vector<int64_t> farthest_point_sample_indices(const Tensor<T>& cloud, int64_t k) {
  detail::check_cloud(cloud, "farthest_point_sample_indices");
  const Tensor<T> c = cloud.contiguous();
  const int64_t n = c.size(0);
  FOREDIFF_CHECK(k >= 1 && k <= n, "farthest_point_sample_indices: k ", k, " must be in [1, N = ", n,
                 "] for cloud of shape ", to_string(cloud.shape()));
  FarthestPointSampler<T> sampler;
  return sampler.sample(c.data(), c.size(1), n, k);
}

// DP3's point_cloud_sampling(cloud, k, 'fps'): [N, C] -> [k, C]. A cloud with N <= k points is returned
// unchanged followed by k - N rows of zeros; otherwise the farthest point sample of all C channels.
template <class T>
Tensor<T> farthest_point_sample(const Tensor<T>& cloud, int64_t k) {
  detail::check_cloud(cloud, "farthest_point_sample");
  FOREDIFF_CHECK(k >= 1, "farthest_point_sample: k ", k, " must be >= 1");
  const Tensor<T> c = cloud.contiguous();
  const int64_t n = c.size(0), ch = c.size(1);
  Tensor<T> out({k, ch});
  if (n <= k) {
    std::copy(c.data(), c.data() + n * ch, out.data());
    return out;
  }
  const std::vector<int64_t> idx = farthest_point_sample_indices(c, k);
  for (int64_t r = 0; r < k; ++r)
    std::copy(c.data() + idx[r] * ch, c.data() + (idx[r] + 1) * ch, out.data() + r * ch);
  return out;
}

// Which boundary counts as inside the box. DP3's MetaWorld / Adroit wrappers keep
// min < xyz < max (strict); kInclusive keeps min <= xyz <= max.
enum class BoxBounds { kInclusive, kStrict };

// Keeps the rows whose xyz lie inside [min, max] on every axis, in their original order: [N, C] -> [M, C].
template <class T>
Tensor<T> crop_box(const Tensor<T>& cloud, const std::array<T, 3>& min_xyz, const std::array<T, 3>& max_xyz,
                   BoxBounds bounds = BoxBounds::kInclusive) {
  detail::check_cloud(cloud, "crop_box");
  const Tensor<T> c = cloud.contiguous();
  const int64_t n = c.size(0), ch = c.size(1);
  const T* p = c.data();
  std::vector<int64_t> keep;
  for (int64_t i = 0; i < n; ++i) {
    bool inside = true;
    for (int a = 0; a < 3 && inside; ++a) {
      const T v = p[i * ch + a];
      inside = bounds == BoxBounds::kStrict ? (v > min_xyz[a] && v < max_xyz[a])
                                            : (v >= min_xyz[a] && v <= max_xyz[a]);
    }
    if (inside) keep.push_back(i);
  }
  Tensor<T> out({static_cast<int64_t>(keep.size()), ch});
  for (size_t r = 0; r < keep.size(); ++r) {
    std::copy(p + keep[r] * ch, p + (keep[r] + 1) * ch, out.data() + static_cast<int64_t>(r) * ch);
  }
  return out;
}

}  // namespace forediff
