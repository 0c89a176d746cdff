// DP3's training windows: SequenceSampler cuts every selected episode into windows of `horizon` frames
// with padding (frames outside the episode repeat its first / last frame), and the episode-level
// train / validation split (get_val_mask, downsample_mask) with forediff's own seeded generator.
#pragma once

#include <algorithm>
#include <cmath>
#include <map>
#include <optional>
#include <string>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/core/rng.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/data/replay_buffer.hpp"

namespace forediff {

// One window: frames [buffer_start, buffer_end) of the buffer fill rows [sample_start, sample_end) of
// the window; rows before sample_start repeat frame buffer_start, rows from sample_end repeat
// buffer_end-1 (DP3's create_indices layout).
struct SequenceWindow {
  int64_t buffer_start = 0;
  int64_t buffer_end = 0;
  int64_t sample_start = 0;
  int64_t sample_end = 0;

  // The buffer frame that fills row r of the window.
  int64_t frame(int64_t r) const {
    return r < sample_start ? buffer_start : r >= sample_end ? buffer_end - 1 : buffer_start + (r - sample_start);
  }
};

// DP3's create_indices. For an episode of length L the window starts run from -pad_before to
// L - sequence_length + pad_after inclusive; pads are clamped to [0, sequence_length-1] as DP3 does.
// Episodes with episode_mask false, and empty episodes, give no windows.
inline std::vector<SequenceWindow> create_sequence_indices(const std::vector<int64_t>& episode_ends,
                                                           int64_t sequence_length,
                                                           const std::vector<bool>& episode_mask,
                                                           int64_t pad_before = 0, int64_t pad_after = 0) {
  FOREDIFF_CHECK(sequence_length >= 1, "create_sequence_indices: sequence_length ", sequence_length,
                 " must be >= 1");
  FOREDIFF_CHECK(episode_mask.size() == episode_ends.size(), "create_sequence_indices: episode_mask has ",
                 episode_mask.size(), " entries for ", episode_ends.size(), " episodes");
  pad_before = std::min(std::max<int64_t>(pad_before, 0), sequence_length - 1);
  pad_after = std::min(std::max<int64_t>(pad_after, 0), sequence_length - 1);
  std::vector<SequenceWindow> out;
  int64_t begin = 0;
  for (size_t i = 0; i < episode_ends.size(); ++i) {
    const int64_t end = episode_ends[i];
    FOREDIFF_CHECK(end >= begin, "create_sequence_indices: episode_ends must be non-decreasing (episode ", i,
                   " ends at ", end, " after ", begin, ")");
    const int64_t length = end - begin;
    if (episode_mask[i] && length > 0) {
      for (int64_t s = -pad_before; s <= length - sequence_length + pad_after; ++s) {
        SequenceWindow w;
        w.buffer_start = std::max<int64_t>(s, 0) + begin;
        w.buffer_end = std::min(s + sequence_length, length) + begin;
        w.sample_start = w.buffer_start - (s + begin);
        w.sample_end = sequence_length - ((s + sequence_length + begin) - w.buffer_end);
        out.push_back(w);
      }
    }
    begin = end;
  }
  return out;
}

// DP3's get_val_mask: no validation episodes when val_ratio <= 0, otherwise
// n_val = min(max(1, round(n_episodes * val_ratio)), n_episodes - 1) (round half to even, as Python's
// round) episodes chosen at random from `seed`. The choice is a partial Fisher-Yates shuffle driven by
// forediff::Generator, so the same seed picks different episodes than DP3's numpy default_rng.
inline std::vector<bool> get_val_mask(int64_t n_episodes, double val_ratio, uint64_t seed = 0) {
  FOREDIFF_CHECK(n_episodes >= 0, "get_val_mask: n_episodes ", n_episodes, " must be >= 0");
  std::vector<bool> mask(static_cast<size_t>(n_episodes), false);
  if (!(val_ratio > 0) || n_episodes == 0) return mask;
  const int64_t rounded = static_cast<int64_t>(std::nearbyint(static_cast<double>(n_episodes) * val_ratio));
  const int64_t n_val = std::min(std::max<int64_t>(1, rounded), n_episodes - 1);
  std::vector<int64_t> order(static_cast<size_t>(n_episodes));
  for (int64_t i = 0; i < n_episodes; ++i) order[static_cast<size_t>(i)] = i;
  Generator gen(seed);
  for (int64_t i = 0; i < n_val; ++i) {
    const int64_t j = gen.randint(i, n_episodes);
    std::swap(order[static_cast<size_t>(i)], order[static_cast<size_t>(j)]);
    mask[static_cast<size_t>(order[static_cast<size_t>(i)])] = true;
  }
  return mask;
}

// DP3's downsample_mask: when more than max_n episodes are set, keep max_n of them chosen from `seed`
// (same generator caveat as get_val_mask). max_n empty: unchanged.
inline std::vector<bool> downsample_mask(const std::vector<bool>& mask, std::optional<int64_t> max_n,
                                         uint64_t seed = 0) {
  if (!max_n) return mask;
  FOREDIFF_CHECK(*max_n >= 0, "downsample_mask: max_n ", *max_n, " must be >= 0");
  std::vector<int64_t> on;
  for (size_t i = 0; i < mask.size(); ++i) {
    if (mask[i]) on.push_back(static_cast<int64_t>(i));
  }
  if (static_cast<int64_t>(on.size()) <= *max_n) return mask;
  std::vector<bool> out(mask.size(), false);
  Generator gen(seed);
  const int64_t n = static_cast<int64_t>(on.size());
  for (int64_t i = 0; i < *max_n; ++i) {
    const int64_t j = gen.randint(i, n);
    std::swap(on[static_cast<size_t>(i)], on[static_cast<size_t>(j)]);
    out[static_cast<size_t>(on[static_cast<size_t>(i)])] = true;
  }
  return out;
}

// The split DP3's datasets make: train = not val, downsampled to max_train_episodes; validation =
// not train (so episodes dropped by the downsampling land in validation, as in DP3).
struct EpisodeSplit {
  std::vector<bool> train_mask;
  std::vector<bool> val_mask;
};

inline EpisodeSplit split_episodes(int64_t n_episodes, double val_ratio, uint64_t seed = 0,
                                   std::optional<int64_t> max_train_episodes = std::nullopt) {
  const std::vector<bool> val = get_val_mask(n_episodes, val_ratio, seed);
  std::vector<bool> train(val.size());
  for (size_t i = 0; i < val.size(); ++i) train[i] = !val[i];
  EpisodeSplit s;
  s.train_mask = downsample_mask(train, max_train_episodes, seed);
  s.val_mask.resize(val.size());
  for (size_t i = 0; i < val.size(); ++i) s.val_mask[i] = !s.train_mask[i];
  return s;
}

// Windows of `sequence_length` frames over the episodes of a ReplayBuffer. The buffer must outlive
// the sampler. DP3 sets sequence_length = horizon, pad_before = n_obs_steps - 1,
// pad_after = n_action_steps - 1 (see for_policy).
template <class T = float>
class SequenceSampler {
 public:
  // keys empty: every key of the buffer. episode_mask empty: every episode.
  SequenceSampler(const ReplayBuffer<T>& buffer, int64_t sequence_length, int64_t pad_before = 0,
                  int64_t pad_after = 0, std::vector<bool> episode_mask = {},
                  std::vector<std::string> keys = {})
      : buffer_(&buffer), sequence_length_(sequence_length), keys_(std::move(keys)) {
    if (episode_mask.empty()) episode_mask.assign(static_cast<size_t>(buffer.n_episodes()), true);
    FOREDIFF_CHECK(static_cast<int64_t>(episode_mask.size()) == buffer.n_episodes(),
                   "SequenceSampler: episode_mask has ", episode_mask.size(), " entries for ",
                   buffer.n_episodes(), " episodes");
    if (keys_.empty()) keys_ = buffer.keys();
    for (const auto& k : keys_) {
      FOREDIFF_CHECK(buffer.has(k), "SequenceSampler: the buffer has no key '", k, "'");
    }
    windows_ =
        create_sequence_indices(buffer.episode_ends(), sequence_length, episode_mask, pad_before, pad_after);
  }

  // DP3's setting: horizon frames, n_obs_steps - 1 padded before, n_action_steps - 1 after.
  static SequenceSampler for_policy(const ReplayBuffer<T>& buffer, int64_t horizon, int64_t n_obs_steps,
                                    int64_t n_action_steps, std::vector<bool> episode_mask = {},
                                    std::vector<std::string> keys = {}) {
    FOREDIFF_CHECK(n_obs_steps >= 1 && n_action_steps >= 1, "SequenceSampler::for_policy: n_obs_steps ",
                   n_obs_steps, " and n_action_steps ", n_action_steps, " must be >= 1");
    return SequenceSampler(buffer, horizon, n_obs_steps - 1, n_action_steps - 1, std::move(episode_mask),
                           std::move(keys));
  }

  int64_t size() const { return static_cast<int64_t>(windows_.size()); }
  int64_t sequence_length() const { return sequence_length_; }
  const std::vector<std::string>& keys() const { return keys_; }
  const std::vector<SequenceWindow>& windows() const { return windows_; }
  const SequenceWindow& window(int64_t i) const {
    FOREDIFF_CHECK(i >= 0 && i < size(), "SequenceSampler::window: index ", i, " outside [0, ", size(), ")");
    return windows_[static_cast<size_t>(i)];
  }

  // Window i for every key: a new tensor of shape [sequence_length, ...] per key.
  std::map<std::string, Tensor<T>> sample(int64_t i) const {
    const SequenceWindow& w = window(i);
    std::map<std::string, Tensor<T>> out;
    for (const auto& k : keys_) {
      const Tensor<T>& src = (*buffer_)[k];
      Shape shape = src.shape();
      const int64_t row = src.numel() / std::max<int64_t>(shape[0], 1);
      shape[0] = sequence_length_;
      Tensor<T> dst(shape);
      const T* s = src.data();
      T* d = dst.data();
      for (int64_t r = 0; r < sequence_length_; ++r) {
        const int64_t frame = w.frame(r);
        std::copy(s + frame * row, s + (frame + 1) * row, d + r * row);
      }
      out.emplace(k, std::move(dst));
    }
    return out;
  }

 private:
  const ReplayBuffer<T>* buffer_;
  int64_t sequence_length_;
  std::vector<std::string> keys_;
  std::vector<SequenceWindow> windows_;
};

}  // namespace forediff
