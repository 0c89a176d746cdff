// PolicyRunner: what a robot's control loop calls. Each control step it takes the cameras' new frames
// and the robot's state (observe), and when the actions of the last chunk are used up it runs the
// policy on the last n_obs_steps observations (act), giving the next n_action_steps actions to execute,
// as DP3's evaluation runner does:
//
//   runner.reset();
//   runner.observe(cameras, state);
//   for (;;) {
//     const Tensor<float>& actions = runner.act();          // [n_action_steps, action_dim]
//     for (int64_t k = 0; k < actions.size(0); ++k) {
//       robot.execute(actions.data() + k * actions.size(1));
//       runner.observe(capture_cameras(), robot.state());
//     }
//   }
//
// The cloud goes through vision::CloudPipeline, the policy through the planned inference path
// (infer::InferencePlan, batch 1), so after the first call nothing allocates. Not thread-safe: one
// runner per control loop.
#pragma once

#include <chrono>
#include <memory>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/core/finite.hpp"
#include "forediff/core/rng.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/deploy/observation_history.hpp"
#include "forediff/infer/plan.hpp"
#include "forediff/models/diffusion_policy.hpp"
#include "forediff/vision/cloud_pipeline.hpp"

namespace forediff {
namespace deploy {

struct RunnerOptions {
  // The cloud pipeline (crop box, voxel size, ...); num_points is the policy's N. `color` is set from
  // the policy: colour is read from the cameras only when the policy's encoder uses it.
  vision::CloudPipelineOptions cloud;
  infer::PlanOptions plan;  // numeric mode, kernels, threads; batch and num_points are set by the runner
  uint64_t seed = 0;        // of the sampler's initial noise (one stream over the runner's life)
};

class PolicyRunner {
 public:
  PolicyRunner(std::shared_ptr<const DiffusionPolicy<float>> policy, RunnerOptions options)
      : policy_(std::move(policy)), opt_(std::move(options)), generator_(opt_.seed) {
    FOREDIFF_CHECK(policy_ != nullptr, "PolicyRunner: no policy");
    const PolicyConfig& cfg = policy_->config();
    FOREDIFF_CHECK(!cfg.uses_images(),
                   "PolicyRunner: policy 'image' observes camera images, which the runner ",
                   "does not take (its frames are depth clouds); run it through infer::InferencePlan");
    if (cfg.uses_point_cloud()) {
      opt_.cloud.color = cfg.use_pc_color;
      pipeline_ = std::make_unique<vision::CloudPipeline>(opt_.cloud);
      channels_ = policy_->point_cloud_channels();
      FOREDIFF_CHECK(channels_ >= pipeline_->channels(), "PolicyRunner: the policy reads ", channels_,
                     " point channels, fewer than its encoder's ", pipeline_->channels());
      cloud_.assign(size_t(opt_.cloud.num_points * channels_), 0.0f);
    }
    history_ = std::make_unique<ObservationHistory>(
        cfg.n_obs_steps, cfg.state_dim, cfg.uses_point_cloud() ? opt_.cloud.num_points * channels_ : 0);
    opt_.plan.batch = 1;
    opt_.plan.num_points = cfg.uses_point_cloud() ? opt_.cloud.num_points : 0;
    plan_ = std::make_unique<infer::InferencePlan>(*policy_, opt_.plan);
    obs_.agent_pos = Tensor<float>({1, cfg.n_obs_steps, cfg.state_dim});
    if (cfg.uses_point_cloud())
      obs_.point_cloud = Tensor<float>({1, cfg.n_obs_steps, opt_.cloud.num_points, channels_});
  }

  const DiffusionPolicy<float>& policy() const { return *policy_; }
  const RunnerOptions& options() const { return opt_; }
  const ObservationHistory& history() const { return *history_; }
  // The pipeline behind observe (nullptr for a state-only policy); its stats() describe the last cloud.
  const vision::CloudPipeline* pipeline() const { return pipeline_.get(); }
  infer::InferencePlan& plan() { return *plan_; }

  // Forgets the observations (a new episode); the noise stream goes on.
  void reset() { history_->reset(); }

  // One control step's observation: the cameras (ignored, and may be empty, for a state-only policy)
  // and the robot's state (state_dim values, as the policy was trained on).
  void observe(const std::vector<vision::CameraFrame>& cameras, const std::vector<float>& state) {
    const auto t0 = std::chrono::steady_clock::now();
    check_state(state.size());
    if (pipeline_) {
      const int64_t own = pipeline_->channels();
      if (own == channels_) {
        pipeline_->run(cameras, cloud_.data());
      } else {
        // The policy's normaliser covers xyz + rgb but its encoder reads xyz only: rgb stays 0.
        points_.resize(size_t(opt_.cloud.num_points * own));
        pipeline_->run(cameras, points_.data());
        for (int64_t p = 0; p < opt_.cloud.num_points; ++p)
          std::copy(points_.data() + p * own, points_.data() + (p + 1) * own, cloud_.data() + p * channels_);
      }
    }
    history_->push(state.data(), pipeline_ ? cloud_.data() : nullptr);
    observe_ms_ = elapsed_ms(t0);
  }

  // An observation whose cloud is already made: [num_points, channels] floats, as the policy reads them.
  void observe_cloud(const Tensor<float>& cloud, const std::vector<float>& state) {
    check_state(state.size());
    FOREDIFF_CHECK(pipeline_ != nullptr, "PolicyRunner::observe_cloud: policy '",
                   policy_kind_name(policy_->config().policy), "' takes no point cloud");
    FOREDIFF_CHECK(cloud.defined() && cloud.shape() == Shape({opt_.cloud.num_points, channels_}),
                   "PolicyRunner::observe_cloud: cloud ",
                   to_string(cloud.defined() ? cloud.shape() : Shape{}), " must be [", opt_.cloud.num_points,
                   ", ", channels_, "]");
    const Tensor<float> c = cloud.contiguous();
    check_finite(c, "PolicyRunner::observe_cloud: cloud");
    history_->push(state.data(), c.data());
  }

  // The next n_action_steps actions, [n_action_steps, action_dim] (the runner's tensor, overwritten by
  // the next call), from the last n_obs_steps observations.
  const Tensor<float>& act() {
    FOREDIFF_CHECK(!history_->empty(), "PolicyRunner::act: no observation yet (call observe first)");
    const auto t0 = std::chrono::steady_clock::now();
    const PolicyConfig& cfg = policy_->config();
    std::copy(history_->states(), history_->states() + cfg.n_obs_steps * cfg.state_dim,
              obs_.agent_pos.data());
    if (pipeline_)
      std::copy(history_->clouds(), history_->clouds() + cfg.n_obs_steps * history_->cloud_values(),
                obs_.point_cloud.data());
    SampleOptions<float> so;
    so.generator = &generator_;
    const PolicyOutput<float>& out = plan_->predict(obs_, so);
    // A non-finite action never reaches the robot.
    check_finite(out.action, "PolicyRunner::act: the policy's action");
    // A view of the plan's own output, made once: the plan overwrites that tensor in place.
    if (!actions_.defined()) actions_ = out.action.reshape({cfg.n_action_steps, cfg.action_dim});
    act_ms_ = elapsed_ms(t0);
    return actions_;
  }

  // Wall time of the last observe (cloud pipeline included) and act, in milliseconds.
  double last_observe_ms() const { return observe_ms_; }
  double last_act_ms() const { return act_ms_; }

 private:
  void check_state(size_t n) const {
    FOREDIFF_CHECK(int64_t(n) == policy_->config().state_dim, "PolicyRunner: the state has ", n,
                   " values, the policy's agent_pos ", policy_->config().state_dim);
  }
  static double elapsed_ms(std::chrono::steady_clock::time_point t0) {
    return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  }

  std::shared_ptr<const DiffusionPolicy<float>> policy_;
  RunnerOptions opt_;
  Generator generator_;
  std::unique_ptr<vision::CloudPipeline> pipeline_;
  int64_t channels_ = 0;
  std::vector<float> cloud_, points_;
  std::unique_ptr<ObservationHistory> history_;
  std::unique_ptr<infer::InferencePlan> plan_;
  Observation<float> obs_;
  Tensor<float> actions_;
  double observe_ms_ = 0, act_ms_ = 0;
};

}  // namespace deploy
}  // namespace forediff
