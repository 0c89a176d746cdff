// A small synthetic DP3 zarr dataset for training tests: episodes of a point moving on a circle, state
// [cos, sin, height], action a fixed smooth function of the state, and a cloud of 48 points (xyz + rgb)
// around the state's position.
#pragma once

#include <cmath>
#include <cstdint>
#include <random>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "forediff/core/tensor.hpp"
#include "forediff/io/zarr.hpp"

namespace forediff_test {

inline void write_circle_dataset(const std::string& dir, int episodes, int length) {
  using forediff::Tensor;
  const int64_t t_all = int64_t(episodes) * length, n = 48;
  Tensor<float> state({t_all, 3}), action({t_all, 2}), cloud({t_all, n, 6});
  std::vector<int64_t> ends;
  std::mt19937 rng(7);
  std::uniform_real_distribution<float> u(-0.15f, 0.15f);
  std::vector<float> offsets(n * 3);
  for (auto& o : offsets) o = u(rng);
  int64_t f = 0;
  for (int e = 0; e < episodes; ++e) {
    const double phase = 1.1 * e, h = 0.4 * e / episodes;
    for (int t = 0; t < length; ++t, ++f) {
      const double a = 0.12 * t + phase;
      float* s = state.data() + f * 3;
      s[0] = float(std::cos(a)), s[1] = float(std::sin(a)), s[2] = float(h);
      action.data()[f * 2] = float(0.8 * s[0] + s[2]);
      action.data()[f * 2 + 1] = float(-0.6 * s[1] + 0.3 * s[0] * s[0]);
      for (int64_t p = 0; p < n; ++p) {
        float* q = cloud.data() + (f * n + p) * 6;
        for (int c = 0; c < 3; ++c) q[c] = s[c] + offsets[p * 3 + c];
        for (int c = 3; c < 6; ++c) q[c] = float(40 * c + p);
      }
    }
    ends.push_back(f);
  }
  forediff::ZarrGroup root = forediff::ZarrGroup::create(dir);
  forediff::ZarrGroup data = root.create_group("data"), meta = root.create_group("meta");
  data.create_array("state", state);
  data.create_array("action", action);
  data.create_array("point_cloud", cloud);
  meta.create_array("episode_ends", Tensor<int64_t>::from_vector({episodes}, ends));
}

// The policy object of the smallest `policy` the tools' tests train on this dataset (a few seconds per run).
inline nlohmann::json tiny_policy(const std::string& policy) {
  return {{"policy", policy},
          {"horizon", 8},
          {"n_obs_steps", 2},
          {"n_action_steps", 4},
          {"encoder_output_dim", 16},
          {"state_mlp_size", {16}},
          {"down_dims", {16, 32}},
          {"kernel_size", 3},
          {"n_groups", 4},
          {"diffusion_step_embed_dim", 8}};
}

}  // namespace forediff_test
