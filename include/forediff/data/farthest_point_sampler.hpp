// Farthest point sampling on xyz, the sampler behind DP3's point_cloud_sampling (pytorch3d's
// sample_farthest_points with the first point as the start): the first pick is the start index, each
// next one the point whose squared distance to the chosen set is largest (the first such point on ties).
// One implementation for every caller: the coordinates are copied into padded structure-of-arrays
// storage so the distance update vectorises, and large clouds split the scan over a thread team; the
// picks do not depend on the thread count (the arg-max is exact: the largest value, then the first
// index holding it).
#pragma once

#include <algorithm>
#include <cstdint>
#include <limits>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/core/threading.hpp"

namespace forediff {

template <class T>
class FarthestPointSampler {
 public:
  // Picks k of the n points at xyz (x, y, z of point i at xyz[i * stride + 0..2]), starting at `start`.
  // Needs 1 <= k <= n and start < n. The sampler keeps its buffers for the next call.
  const std::vector<int64_t>& sample(const T* xyz, int64_t stride, int64_t n, int64_t k, int64_t start = 0) {
    FOREDIFF_CHECK(k >= 1 && k <= n, "farthest point sampling: k ", k, " must be in [1, N = ", n, "]");
    FOREDIFF_CHECK(start >= 0 && start < n, "farthest point sampling: start index ", start,
                   " must be in [0, N = ", n, ")");
    FOREDIFF_CHECK(n / kLanes < std::numeric_limits<int32_t>::max(), "farthest point sampling: ", n,
                   " points are more than this sampler indexes");
    load(xyz, stride, n);
    picks_.assign(1, start);
    const int64_t blocks = padded_ / kLanes;
    // Splitting pays off only when a pass over the cloud outweighs a barrier per pick (and never inside
    // another parallel region, such as environments stepped in parallel).
    int team = 1;
#ifdef _OPENMP
    if (n >= 2 * kMinPointsPerThread && !omp_in_parallel())
      team = int(std::min<int64_t>(get_num_threads(), n / kMinPointsPerThread));
#endif
    if (team <= 1) {
      for (int64_t s = 1; s < k; ++s) picks_.push_back(scan(picks_.back(), 0, blocks).index);
      return picks_;
    }
#ifdef _OPENMP
    std::vector<Best> partial(static_cast<size_t>(team));
#pragma omp parallel num_threads(team)
    {
      const int t = omp_get_thread_num(), nt = omp_get_num_threads();
      const int64_t lo = blocks * t / nt, hi = blocks * (t + 1) / nt;
      for (int64_t s = 1; s < k; ++s) {
        partial[static_cast<size_t>(t)] = scan(picks_.back(), lo, hi);
#pragma omp barrier
#pragma omp single
        {
          Best b = partial[0];
          for (int i = 1; i < nt; ++i)
            if (partial[size_t(i)].value > b.value) b = partial[size_t(i)];  // ties keep the lower range
          picks_.push_back(b.index);
        }  // the single's implied barrier publishes the pick
      }
    }
#endif
    return picks_;
  }

 private:
  static constexpr int64_t kLanes = 16;
  static constexpr int64_t kMinPointsPerThread = 16384;
  struct Best {
    T value;
    int64_t index;
  };

  void load(const T* xyz, int64_t stride, int64_t n) {
    padded_ = (n + kLanes - 1) / kLanes * kLanes;
    x_.resize(size_t(padded_)), y_.resize(size_t(padded_)), z_.resize(size_t(padded_));
    min_d2_.resize(size_t(padded_));
    for (int64_t i = 0; i < n; ++i) {
      x_[size_t(i)] = xyz[i * stride], y_[size_t(i)] = xyz[i * stride + 1],
      z_[size_t(i)] = xyz[i * stride + 2];
      min_d2_[size_t(i)] = std::numeric_limits<T>::infinity();
    }
    // Padding sits at the first point and starts below every real distance, so it is never picked.
    for (int64_t i = n; i < padded_; ++i) {
      x_[size_t(i)] = x_[0], y_[size_t(i)] = y_[0], z_[size_t(i)] = z_[0];
      min_d2_[size_t(i)] = T(-1);
    }
  }

  // Folds the distances to point `last` into blocks [lo, hi) and returns their largest value with the
  // first index holding it.
  Best scan(int64_t last, int64_t lo, int64_t hi) {
    const T lx = x_[size_t(last)], ly = y_[size_t(last)], lz = z_[size_t(last)];
    // Per lane: the largest value so far and the first block holding it (blocks ascend, so a strictly
    // larger value moves it and an equal one keeps the earlier block).
    T lane_max[kLanes];
    int32_t lane_block[kLanes];
    std::fill(lane_max, lane_max + kLanes, T(-1));
    std::fill(lane_block, lane_block + kLanes, int32_t(lo));
    const T *xs = x_.data(), *ys = y_.data(), *zs = z_.data();
    T* md = min_d2_.data();
    for (int64_t b = lo; b < hi; ++b) {
      const int64_t o = b * kLanes;
      for (int64_t l = 0; l < kLanes; ++l) {
        const T dx = xs[o + l] - lx, dy = ys[o + l] - ly, dz = zs[o + l] - lz;
        // Summed x, y, z in this order, rounded per operation, as the float32 reference does.
        const T xx = dx * dx, yy = dy * dy, zz = dz * dz;
        const T d2 = (xx + yy) + zz;
        const T m = d2 < md[o + l] ? d2 : md[o + l];
        md[o + l] = m;
        const bool larger = m > lane_max[l];
        lane_max[l] = larger ? m : lane_max[l];
        lane_block[l] = larger ? int32_t(b) : lane_block[l];
      }
    }
    Best best{T(-1), lo * kLanes};
    for (int64_t l = 0; l < kLanes; ++l) {
      const int64_t i = int64_t(lane_block[l]) * kLanes + l;
      if (lane_max[l] > best.value || (lane_max[l] == best.value && i < best.index)) best = {lane_max[l], i};
    }
    return best;
  }

  int64_t padded_ = 0;
  std::vector<T> x_, y_, z_, min_d2_;
  std::vector<int64_t> picks_;
};

}  // namespace forediff
