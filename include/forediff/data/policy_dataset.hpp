// A DP3 zarr dataset prepared for a policy's training: the arrays renamed to the policy's observation
// keys (point_cloud, agent_pos, action, the cameras), clouds reduced by farthest point sampling, camera
// images (uint8 [T, H, W, C], data/img) resized to the policy's input by area averaging and kept as uint8,
// the episode split and DP3's training / validation windows (sequence_sampler.hpp); and gathering windows
// into batches (images converted to floating point there, one batch at a time).
// The policy's needs arrive as plain numbers in a DatasetSpec (TrainConfig::dataset_spec fills one), so
// this layer knows nothing of models/.
#pragma once

#include <algorithm>
#include <map>
#include <optional>
#include <string>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/core/threading.hpp"
#include "forediff/data/point_cloud.hpp"
#include "forediff/data/replay_buffer.hpp"
#include "forediff/data/sequence_sampler.hpp"
#include "forediff/vision/image_resize.hpp"

namespace forediff {

// The training configuration's `data` object: which arrays of the store to read, and the cloud size.
struct DataOptions {
  // Points per training cloud. Absent (JSON null): the clouds as the dataset stores them, as DP3 trains
  // (its MetaWorld demonstrations hold 1024 points). A number: clouds with more points are reduced to it
  // by farthest point sampling, clouds with fewer are used as they are.
  std::optional<int64_t> num_points;
  std::string point_cloud_key = "point_cloud";
  std::string state_key = "state";
  std::string action_key = "action";
  // The array of each camera of an image policy: image_keys[<camera>] (absent: data/<camera>; the image
  // policy's default camera "image" reads DP3's data/img).
  std::map<std::string, std::string> image_keys{{"image", "img"}};
  std::string image_array(const std::string& camera) const {
    const auto it = image_keys.find(camera);
    return it == image_keys.end() ? camera : it->second;
  }
  // A chunk file of the store that does not exist: an error, or read as the array's fill_value
  // (io/zarr.hpp says when a store legitimately lacks chunks).
  ZarrMissingChunks missing_chunks = ZarrMissingChunks::kError;
};

// What prepare_dataset reads, how it splits the episodes and cuts the windows.
struct DatasetSpec {
  DataOptions data;
  // The episode split (DP3's get_val_mask and max_train_episodes).
  double val_ratio = 0.02;
  uint64_t seed = 0;
  std::optional<int64_t> max_train_episodes;
  // What the policy reads: clouds (with at least cloud_channels channels) or not, and the widths its
  // configuration names (absent: whatever the data holds).
  bool point_clouds = true;
  int64_t cloud_channels = 3;
  std::optional<int64_t> state_dim, action_dim;
  // The image policy's cameras, and the [C, H, W] its images are brought to (empty: no cameras).
  std::vector<std::string> cameras;
  int64_t image_channels = 3, image_height = 0, image_width = 0;
  // DP3's windows: `horizon` frames, n_obs_steps - 1 padded before, n_action_steps - 1 after; a batch
  // holds `observation_frames` frames of observations and the whole horizon of actions.
  int64_t horizon = 16, n_obs_steps = 2, n_action_steps = 8, observation_frames = 2;
};

struct PreparedDataset {
  ReplayBuffer<float> buffer;  // point_cloud (when the spec reads clouds), agent_pos, action
  // Per camera uint8 [T, H, W, C] at the policy's input size (image policies).
  std::map<std::string, Tensor<uint8_t>> images;
  std::vector<SequenceWindow> train_windows, val_windows;
  int64_t n_train_episodes = 0, n_val_episodes = 0;
  int64_t horizon = 0, observation_frames = 0;

  int64_t state_dim() const { return buffer["agent_pos"].size(1); }
  int64_t action_dim() const { return buffer["action"].size(1); }
};

// Windows gathered into tensors: point_cloud [B, frames, N, C] (undefined without clouds), agent_pos
// [B, frames, state_dim], action [B, horizon, action_dim] and per camera images [B, frames, C, H, W] in
// [0, 255], raw.
struct WindowBatch {
  Tensor<float> point_cloud, agent_pos, action;
  std::map<std::string, Tensor<float>> images;
};

// One camera's images, data/<array> uint8 [T, H, W, C], at the spec's size (vision/image_resize.hpp).
inline Tensor<uint8_t> load_camera_images(const std::string& store, const std::string& array,
                                          const DatasetSpec& spec, int64_t frames) {
  const ZarrGroup data = ZarrGroup::open(store).group("data");
  FOREDIFF_CHECK(data.has_array(array), "train: dataset '", store, "' has no data/", array,
                 " (the image policy's camera images; data.image_keys names the array of each camera)");
  const ZarrArray a = data.array(array);
  FOREDIFF_CHECK(a.dtype() == DType::U8 && a.dim() == 4, "train: data/", array,
                 " must be uint8 images [T, H, W, C], is ", numpy_typestr(a.dtype()), " ",
                 to_string(a.shape()));
  FOREDIFF_CHECK(a.shape()[0] == frames, "train: data/", array, " has ", a.shape()[0],
                 " frames, the dataset ", frames);
  FOREDIFF_CHECK(a.shape()[3] == spec.image_channels, "train: data/", array, " has ", a.shape()[3],
                 " channels, the policy's image.shape ", spec.image_channels);
  return vision::resize_images_area(a.read<uint8_t>(spec.data.missing_chunks), spec.image_height,
                                    spec.image_width, "train: data/" + array);
}

// Reads the store's arrays the spec names. Every problem (no frames, wrong ranks, too few cloud channels,
// widths other than the spec's, no training window) is a forediff::Error naming the array, raised
// before the clouds are reduced.
inline PreparedDataset prepare_dataset(const std::string& store, const DatasetSpec& spec) {
  const DataOptions& keys = spec.data;
  const bool clouds = spec.point_clouds;
  std::vector<std::string> read{keys.state_key, keys.action_key};
  if (clouds) read.push_back(keys.point_cloud_key);
  ReplayBuffer<float> raw = ReplayBuffer<float>::load(store, read, "meta/episode_ends", keys.missing_chunks);
  FOREDIFF_CHECK(raw.n_episodes() > 0 && raw.n_frames() > 0, "train: dataset '", store, "' has no frames");
  auto rows = [&](const std::string& key, const char* role, const std::optional<int64_t>& width,
                  const char* width_name) {
    const Tensor<float>& t = raw[key];
    FOREDIFF_CHECK(t.dim() == 2, "train: data/", key, " (", role, ") must be [T, D], has shape ", to_string(t.shape()));
    FOREDIFF_CHECK(!width || *width == t.size(1), "train: policy.", width_name, " is ", width ? *width : 0,
                   " but data/", key, " has shape ", to_string(t.shape()));
    return t;
  };
  std::map<std::string, Tensor<float>> arrays;
  arrays["agent_pos"] = rows(keys.state_key, "state", spec.state_dim, "state_dim");
  arrays["action"] = rows(keys.action_key, "action", spec.action_dim, "action_dim");
  if (clouds) {
    const Tensor<float>& cloud = raw[keys.point_cloud_key];
    const int64_t need = spec.cloud_channels;
    FOREDIFF_CHECK(cloud.dim() == 3 && cloud.size(2) >= need, "train: data/", keys.point_cloud_key,
                   " must be [T, N, C] with C >= ", need, ", has shape ", to_string(cloud.shape()));
    const int64_t t = cloud.size(0), n = cloud.size(1), c = cloud.size(2);
    const int64_t k = keys.num_points ? std::min(*keys.num_points, n) : n;
    if (k == n) {
      arrays["point_cloud"] = cloud;
    } else {
      Tensor<float> reduced({t, k, c});
      parallel_for_chunks(t, 8, [&](int64_t b, int64_t e) {
        for (int64_t f = b; f < e; ++f) {
          const Tensor<float> r = farthest_point_sample(cloud.select(0, f), k);
          std::copy(r.data(), r.data() + k * c, reduced.data() + f * k * c);
        }
      });
      arrays["point_cloud"] = reduced;
    }
  }
  PreparedDataset d;
  d.buffer = ReplayBuffer<float>::from_tensors(std::move(arrays), raw.episode_ends(), store);
  for (const std::string& camera : spec.cameras)
    d.images[camera] = load_camera_images(store, keys.image_array(camera), spec, d.buffer.n_frames());
  const int64_t episodes = d.buffer.n_episodes();
  const EpisodeSplit split = split_episodes(episodes, spec.val_ratio, spec.seed, spec.max_train_episodes);
  for (bool b : split.train_mask) d.n_train_episodes += b;
  // DP3 holds out the val-mask episodes only; episodes dropped by max_train_episodes are unused.
  const std::vector<bool> val_only = get_val_mask(episodes, spec.val_ratio, spec.seed);
  for (bool b : val_only) d.n_val_episodes += b;
  d.horizon = spec.horizon;
  d.observation_frames = spec.observation_frames;
  const int64_t h = spec.horizon, pad_before = spec.n_obs_steps - 1, pad_after = spec.n_action_steps - 1;
  d.train_windows = create_sequence_indices(d.buffer.episode_ends(), h, split.train_mask, pad_before, pad_after);
  d.val_windows = create_sequence_indices(d.buffer.episode_ends(), h, val_only, pad_before, pad_after);
  FOREDIFF_CHECK(!d.train_windows.empty(), "train: no training windows (", d.n_train_episodes,
                 " training episodes, horizon ", h, ")");
  return d;
}

// Gathers windows idx[0..n) of `windows` into a batch, with DP3's edge padding.
inline WindowBatch gather_batch(const PreparedDataset& d, const std::vector<SequenceWindow>& windows, const int64_t* idx,
                                int64_t n) {
  auto gather = [&](const std::string& key, int64_t rows) {
    const Tensor<float>& src = d.buffer[key];
    const int64_t row = src.numel() / src.size(0);
    Shape shape = src.shape();
    shape[0] = rows;
    shape.insert(shape.begin(), n);
    Tensor<float> out(shape);
    for (int64_t b = 0; b < n; ++b) {
      const SequenceWindow& w = windows[static_cast<size_t>(idx[b])];
      for (int64_t r = 0; r < rows; ++r) {
        const int64_t f = w.frame(r);
        std::copy(src.data() + f * row, src.data() + (f + 1) * row, out.data() + (b * rows + r) * row);
      }
    }
    return out;
  };
  WindowBatch batch;
  for (const auto& [camera, src] : d.images) {
    // [T, H, W, C] uint8 -> [n, frames, C, H, W] float.
    const int64_t H = src.size(1), W = src.size(2), C = src.size(3), rows = d.observation_frames;
    Tensor<float> out = Tensor<float>::uninitialized({n, rows, C, H, W});
    for (int64_t b = 0; b < n; ++b) {
      const SequenceWindow& w = windows[static_cast<size_t>(idx[b])];
      for (int64_t r = 0; r < rows; ++r) {
        const uint8_t* s = src.data() + w.frame(r) * H * W * C;
        float* o = out.data() + (b * rows + r) * C * H * W;
        for (int64_t y = 0; y < H; ++y)
          for (int64_t x = 0; x < W; ++x)
            for (int64_t c = 0; c < C; ++c)
              o[(c * H + y) * W + x] = static_cast<float>(s[(y * W + x) * C + c]);
      }
    }
    batch.images[camera] = std::move(out);
  }
  batch.agent_pos = gather("agent_pos", d.observation_frames);
  if (d.buffer.has("point_cloud")) batch.point_cloud = gather("point_cloud", d.observation_frames);
  batch.action = gather("action", d.horizon);
  return batch;
}

}  // namespace forediff
