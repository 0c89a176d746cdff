// The checks at predict_action's trust boundary, shared by every caller that takes observations from
// outside (forediff-infer's files, the Python bindings' arrays): an observation, and the optional
// initial noise, must fit the policy that acts on it, with every value finite; and an action is never
// handed on when it is not finite (a robot would execute it). Messages start with `source` (a file name,
// or "obs") and name the tensor, its shape and what the policy expects.
#pragma once

#include <map>
#include <string>

#include "forediff/core/error.hpp"
#include "forediff/core/finite.hpp"
#include "forediff/core/shape.hpp"
#include "forediff/models/diffusion_policy.hpp"

namespace forediff {

// The shape half of check_observation, on shapes alone (a null shape: that tensor is absent), so a caller
// can check before it copies anything. point_cloud [B, n_obs_steps, N, C] is required for point-cloud
// policies (C: point_cloud_channels()) and, for the others, only its rank is checked; agent_pos is
// [B, n_obs_steps, state_dim] with B >= 1; noise, where given, [B, horizon, action_dim].
template <class T>
void check_observation_shapes(const DiffusionPolicy<T>& policy, const Shape& agent_pos,
                              const Shape* point_cloud, const Shape* noise, const std::string& source) {
  const PolicyConfig& cfg = policy.config();
  FOREDIFF_CHECK(agent_pos.size() == 3, source, ": 'agent_pos' has shape ", to_string(agent_pos),
                 ", expected 3 dimensions [B, n_obs_steps, state_dim]");
  const int64_t batch = agent_pos[0];
  FOREDIFF_CHECK(batch >= 1, source, ": 'agent_pos' ", to_string(agent_pos),
                 " holds no sample (batch size 0)");
  FOREDIFF_CHECK(agent_pos[1] == cfg.n_obs_steps, source, ": agent_pos has ", agent_pos[1],
                 " frames, the policy observes n_obs_steps = ", cfg.n_obs_steps);
  FOREDIFF_CHECK(agent_pos[2] == cfg.state_dim, source, ": agent_pos has ", agent_pos[2],
                 " values per frame, the policy's state_dim is ", cfg.state_dim);
  if (point_cloud)
    FOREDIFF_CHECK(point_cloud->size() == 4, source, ": 'point_cloud' has shape ", to_string(*point_cloud),
                   ", expected 4 dimensions [B, n_obs_steps, N, C]");
  if (cfg.uses_point_cloud()) {
    FOREDIFF_CHECK(point_cloud, source, ": policy '", cfg.policy,
                   "' observes a point_cloud [B, n_obs_steps, N, C]", " and the observation has none");
    const Shape& pc = *point_cloud;
    FOREDIFF_CHECK(pc[0] == batch && pc[1] == cfg.n_obs_steps && pc[2] >= 1, source, ": point_cloud ",
                   to_string(pc), " must be [", batch, ", ", cfg.n_obs_steps, ", N >= 1, C]");
    FOREDIFF_CHECK(pc[3] == policy.point_cloud_channels(), source, ": point_cloud has ", pc[3],
                   " channels per point, the policy takes ", policy.point_cloud_channels());
  }
  if (noise)
    FOREDIFF_CHECK(*noise == Shape({batch, cfg.horizon, cfg.action_dim}), source, ": noise ",
                   to_string(*noise), " must be [", batch, ", ", cfg.horizon, ", ", cfg.action_dim, "]");
}

// The image policy's cameras: every key of config.image.keys present as [B, n_obs_steps, C, H, W]
// (config.image.shape), `batch` the agent_pos batch; `images` maps each camera to its shape.
inline void check_observation_images(const PolicyConfig& cfg, const std::map<std::string, Shape>& images,
                                     int64_t batch, const std::string& source) {
  if (!cfg.uses_images()) return;
  const ImageConfig& im = cfg.image;
  for (const std::string& key : im.keys) {
    const auto it = images.find(key);
    FOREDIFF_CHECK(it != images.end(), source, ": policy 'image' observes camera '", key,
                   "' [B, n_obs_steps, C, H, W] and the observation has none (its cameras: ",
                   im.key_list(), ")");
    const Shape want{batch, cfg.n_obs_steps, im.channels(), im.height(), im.width()};
    FOREDIFF_CHECK(it->second == want, source, ": images '", key, "' ", to_string(it->second), " must be ",
                   to_string(want), " (config.image.shape; vision/image_resize.hpp resizes other sizes)");
  }
}

// Shapes as above, then every value finite.
template <class T>
void check_observation(const DiffusionPolicy<T>& policy, const Observation<T>& obs, const Tensor<T>* noise,
                       const std::string& source) {
  FOREDIFF_CHECK(obs.agent_pos.defined(), source, ": the observation has no 'agent_pos'");
  const Shape* pc = obs.point_cloud.defined() ? &obs.point_cloud.shape() : nullptr;
  const Shape* nz = noise && noise->defined() ? &noise->shape() : nullptr;
  check_observation_shapes(policy, obs.agent_pos.shape(), pc, nz, source);
  std::map<std::string, Shape> image_shapes;
  for (const auto& [key, t] : obs.images)
    if (t.defined()) image_shapes[key] = t.shape();
  check_observation_images(policy.config(), image_shapes, obs.agent_pos.size(0), source);
  for (const auto& [key, t] : obs.images) check_finite(t, source + ": images '" + key + "'");
  check_finite(obs.agent_pos, source + ": 'agent_pos'");
  check_finite(obs.point_cloud, source + ": 'point_cloud'");
  if (nz) check_finite(*noise, source + ": 'noise'");
}

// Refuses a non-finite action or trajectory; `source` names the policy (e.g. its checkpoint).
template <class T>
void check_policy_output(const PolicyOutput<T>& out, const std::string& source) {
  check_finite(out.action, source + ": the policy's action");
  check_finite(out.action_pred, source + ": the policy's action_pred");
}

}  // namespace forediff
