// ReplayBuffer: a DP3 dataset (zarr store with data/<key> arrays of T frames and meta/episode_ends)
// held in memory as Tensor<T> per key, with episode boundaries. Mirrors DP3's ReplayBuffer.copy_from_path
// for the keys a policy trains on.
#pragma once

#include <map>
#include <string>
#include <utility>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/io/zarr.hpp"

namespace forediff {

template <class T = float>
class ReplayBuffer {
 public:
  ReplayBuffer() = default;

  // Loads data/<key> for every key (empty: every array under data/) and the int64 episode ends.
  // Arrays are converted to T (DP3 trains on float32 point clouds, states and actions). `missing` says
  // what a chunk file that does not exist is (io/zarr.hpp): an error by default.
  static ReplayBuffer load(const std::string& store_dir,
                           const std::vector<std::string>& keys = {"point_cloud", "state", "action"},
                           const std::string& episode_ends_path = "meta/episode_ends",
                           ZarrMissingChunks missing = ZarrMissingChunks::kError) {
    const ZarrGroup root = ZarrGroup::open(store_dir);
    FOREDIFF_CHECK(root.has_group("data"), "ReplayBuffer::load: '", store_dir,
                   "' has no 'data' group (a DP3 dataset holds data/<key> arrays and meta/episode_ends)");
    FOREDIFF_CHECK(root.has_array(episode_ends_path), "ReplayBuffer::load: '", store_dir, "' has no array '",
                   episode_ends_path, "'");
    const ZarrGroup data = root.group("data");
    const std::vector<std::string> names = keys.empty() ? data.arrays() : keys;
    const ZarrArray ends_arr = root.array(episode_ends_path);
    FOREDIFF_CHECK(ends_arr.dim() == 1, "ReplayBuffer::load: '", episode_ends_path,
                   "' must be 1-D, has shape ", to_string(ends_arr.shape()));
    const Tensor<int64_t> ends = ends_arr.read<int64_t>(missing);
    std::map<std::string, Tensor<T>> arrays;
    for (const auto& k : names) {
      FOREDIFF_CHECK(data.has_array(k), "ReplayBuffer::load: '", store_dir, "/data' has no array '", k,
                     "' (it has: ", join(data.arrays()), ")");
      arrays[k] = data.array(k).template read<T>(missing);
    }
    return from_tensors(std::move(arrays), ends.to_vector(), store_dir);
  }

  // Builds a buffer from tensors already in memory (all with the same leading frame count).
  static ReplayBuffer from_tensors(std::map<std::string, Tensor<T>> arrays, std::vector<int64_t> episode_ends,
                                   const std::string& source = "ReplayBuffer") {
    ReplayBuffer rb;
    rb.ends_ = std::move(episode_ends);
    int64_t prev = 0;
    for (size_t i = 0; i < rb.ends_.size(); ++i) {
      FOREDIFF_CHECK(rb.ends_[i] >= prev, "ReplayBuffer: ", source,
                     ": episode_ends must be non-decreasing and >= 0, ", "but episode_ends[", i,
                     "] = ", rb.ends_[i], " follows ", prev);
      prev = rb.ends_[i];
    }
    rb.n_frames_ = rb.ends_.empty() ? 0 : rb.ends_.back();
    for (auto& [k, t] : arrays) {
      FOREDIFF_CHECK(t.defined() && t.dim() >= 1, "ReplayBuffer: ", source, ": array '", k,
                     "' must have a leading frame axis, has shape ",
                     to_string(t.defined() ? t.shape() : Shape{}));
      FOREDIFF_CHECK(t.size(0) == rb.n_frames_, "ReplayBuffer: ", source, ": array '", k, "' has ", t.size(0),
                     " frames (shape ", to_string(t.shape()), ") but the last episode end is ", rb.n_frames_,
                     "; every array must hold exactly the frames of all episodes");
      rb.keys_.push_back(k);
      rb.arrays_[k] = t.contiguous();
    }
    return rb;
  }

  const std::vector<std::string>& keys() const { return keys_; }
  bool has(const std::string& key) const { return arrays_.count(key) > 0; }
  // The whole array for `key`, shape [n_frames, ...].
  const Tensor<T>& operator[](const std::string& key) const {
    auto it = arrays_.find(key);
    FOREDIFF_CHECK(it != arrays_.end(), "ReplayBuffer: no key '", key, "' (keys: ", join(keys_), ")");
    return it->second;
  }
  const std::vector<int64_t>& episode_ends() const { return ends_; }
  int64_t n_episodes() const { return static_cast<int64_t>(ends_.size()); }
  int64_t n_frames() const { return n_frames_; }
  // Frames [begin, end) of episode i.
  std::pair<int64_t, int64_t> episode_range(int64_t i) const {
    FOREDIFF_CHECK(i >= 0 && i < n_episodes(), "ReplayBuffer::episode_range: episode ", i, " outside [0, ",
                   n_episodes(), ")");
    return {i == 0 ? 0 : ends_[static_cast<size_t>(i - 1)], ends_[static_cast<size_t>(i)]};
  }
  int64_t episode_length(int64_t i) const {
    const auto r = episode_range(i);
    return r.second - r.first;
  }
  std::vector<int64_t> episode_lengths() const {
    std::vector<int64_t> out;
    for (int64_t i = 0; i < n_episodes(); ++i) out.push_back(episode_length(i));
    return out;
  }
  // Frames of episode i for `key`, a view of shape [length, ...].
  Tensor<T> episode(const std::string& key, int64_t i) const {
    const auto r = episode_range(i);
    return (*this)[key].narrow(0, r.first, r.second - r.first);
  }

 private:
  static std::string join(const std::vector<std::string>& v) {
    std::string s;
    for (const auto& x : v) s += (s.empty() ? "" : ", ") + x;
    return s.empty() ? "none" : s;
  }

  std::vector<std::string> keys_;
  std::map<std::string, Tensor<T>> arrays_;
  std::vector<int64_t> ends_;
  int64_t n_frames_ = 0;
};

}  // namespace forediff
