// Voxel-grid downsampling: every occupied voxel of a lattice aligned to the world origin becomes the
// mean of its points (all channels averaged, as Open3D's voxel_down_sample does). A lattice fixed in
// the world, not at the cloud's bounding box, keeps a static scene's voxels the same from frame to frame.
// Voxels keep the order in which their first point arrived, so the result depends only on the order of
// the points added.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "forediff/core/error.hpp"

namespace forediff {
namespace vision {

// Integer voxel coordinates must lie in [-kVoxelCoordinateLimit, kVoxelCoordinateLimit) to pack into a key.
inline constexpr int64_t kVoxelCoordinateLimit = int64_t(1) << 20;

// The key of voxel (ix, iy, iz): 21 bits per coordinate, each offset by kVoxelCoordinateLimit. The
// voxel holding point p is floor(p / voxel_size) per axis.
inline uint64_t pack_voxel_key(int64_t ix, int64_t iy, int64_t iz) {
  return (uint64_t(ix + kVoxelCoordinateLimit) << 42) | (uint64_t(iy + kVoxelCoordinateLimit) << 21) |
         uint64_t(iz + kVoxelCoordinateLimit);
}

// Sums and counts per voxel in an open-addressing hash table. reset() keeps the memory, so an
// accumulator reused frame after frame stops allocating once it has seen the largest frame.
class VoxelAccumulator {
 public:
  void reset(int channels) {
    channels_ = channels;
    keys_.clear(), sums_.clear(), counts_.clear();
    std::fill(slots_.begin(), slots_.end(), kEmpty);
  }

  int channels() const { return channels_; }
  int64_t voxels() const { return int64_t(counts_.size()); }

  // Adds `count` points whose channel sums are `sums` (channels() values) to voxel `key`.
  void add(uint64_t key, const double* sums, int64_t count = 1) {
    const int64_t v = find_or_insert(key);
    double* s = sums_.data() + v * channels_;
    for (int c = 0; c < channels_; ++c) s[c] += sums[c];
    counts_[size_t(v)] += count;
  }

  // Adds another accumulator's voxels (sums and counts), in their order, after this one's.
  void merge(const VoxelAccumulator& other) {
    FOREDIFF_CHECK(other.channels_ == channels_, "VoxelAccumulator::merge: ", other.channels_,
                   " channels into ", channels_);
    for (int64_t i = 0; i < other.voxels(); ++i)
      add(other.keys_[size_t(i)], other.sums_.data() + i * channels_, other.counts_[size_t(i)]);
  }

  // The mean of every voxel, in order: voxels() rows of channels() floats.
  void write_means(float* out) const {
    for (int64_t v = 0; v < voxels(); ++v) {
      const double n = double(counts_[size_t(v)]);
      for (int c = 0; c < channels_; ++c)
        out[v * channels_ + c] = float(sums_[size_t(v * channels_ + c)] / n);
    }
  }

 private:
  static constexpr int64_t kEmpty = -1;

  int64_t find_or_insert(uint64_t key) {
    if (2 * (voxels() + 1) > int64_t(slots_.size())) grow();
    const uint64_t mask = slots_.size() - 1;
    for (uint64_t s = slot_of(key);; s = (s + 1) & mask) {
      const int64_t v = slots_[s];
      if (v == kEmpty) {
        slots_[s] = voxels();
        keys_.push_back(key);
        sums_.resize(sums_.size() + size_t(channels_), 0.0);
        counts_.push_back(0);
        return slots_[s];
      }
      if (keys_[size_t(v)] == key) return v;
    }
  }

  void grow() {
    slots_.assign(std::max<size_t>(1024, 2 * slots_.size()), kEmpty);
    slot_shift_ = 64;
    for (size_t n = slots_.size(); n > 1; n >>= 1) --slot_shift_;
    const uint64_t mask = slots_.size() - 1;
    for (int64_t v = 0; v < voxels(); ++v) {
      uint64_t s = slot_of(keys_[size_t(v)]);
      while (slots_[s] != kEmpty) s = (s + 1) & mask;
      slots_[s] = v;
    }
  }

  // Fibonacci hashing: the product's high bits depend on every bit of the key (its low bits would see
  // only the key's low bits, the z coordinate).
  uint64_t slot_of(uint64_t key) const { return (key * 0x9E3779B97F4A7C15ull) >> slot_shift_; }

  int channels_ = 3;
  std::vector<int64_t> slots_;  // voxel index per slot, kEmpty where free; size a power of two
  int slot_shift_ = 64;         // 64 - log2(slots_.size())
  std::vector<uint64_t> keys_;
  std::vector<double> sums_;
  std::vector<int64_t> counts_;
};

}  // namespace vision
}  // namespace forediff
