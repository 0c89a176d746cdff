// Adroit tasks behind forediff's Env interface (envs/env.hpp) as DP3's Adroit wrappers run them: DP3's
// action repeat 2 (a DP3 step is two env steps, the second skipped once done), episodes of 100 (door,
// hammer) and 50 (pen) DP3 steps or until pen drops, agent_pos (24 hand joints) as the state, 84x84
// clouds of num_points xyz+rgb rows, the DAPG expert's clipped mean action, DP3's demo rule and its
// runner's score; registration under "adroit/<task>" for make_env and the CLIs.
#pragma once

#include <algorithm>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "forediff/envs/adroit/expert.hpp"
#include "forediff/envs/adroit/render.hpp"
#include "forediff/envs/adroit/tasks.hpp"
#include "forediff/envs/env.hpp"
#include "forediff/envs/registry.hpp"

namespace forediff {
namespace adroit {

struct AdroitEnvOptions {
  std::string assets_dir;    // empty: $FOREDIFF_ADROIT_ASSETS
  std::string experts_dir;   // empty: resolve_experts_dir's order (read at the first expert_action)
  int64_t num_points = 512;  // 0: no clouds, no renderer (state-only, fast)
  bool clouds = true;        // false: the render's frame only, no cloud (EnvOptions::clouds)
  Fidelity fidelity = Fidelity::dp3();
  CloudOptions cloud;
};

class AdroitEnv : public Env {
 public:
  static constexpr int kActionRepeat = 2;     // DP3's BasicAdroitEnv num_repeats
  static constexpr int64_t kDemoSteps = 100;  // DP3's demo loop: at least 100 DP3 steps, whatever done says
  static constexpr int64_t kDemoMinGoalSubsteps = 10;

  AdroitEnv(const std::string& task, AdroitEnvOptions opt = {})
      : opt_(std::move(opt)), sim_(make_task(task, opt_.assets_dir, opt_.fidelity)) {
    FOREDIFF_CHECK(opt_.num_points >= 0, "AdroitEnv: num_points ", opt_.num_points, " must be >= 0");
    if (opt_.num_points > 0) camera_ = make_cloud_camera(*sim_, opt_.cloud);
  }

  std::string name() const override { return "adroit/" + sim_->spec().name; }
  int64_t action_dim() const override { return sim_->action_dim(); }
  int64_t state_dim() const override { return HandEnv::kHandJoints; }
  int64_t num_points() const override { return opt_.num_points; }
  // gym's time limit in DP3 steps: 100 door and hammer, 50 pen.
  int64_t max_episode_steps() const override { return sim_->spec().time_limit / kActionRepeat; }
  void set_render_cloud(bool on) override { render_ = on; }
  // DP3's gen_demonstration_expert.py: 100 steps, kept with >= 10 goal sub-steps.
  DemoRule demo_rule() const override { return {false, kDemoMinGoalSubsteps, true, kDemoSteps}; }

  EnvObservation reset(uint64_t seed) override {
    sim_->reset(seed);
    step_ = 0;
    return observe();
  }

  // One DP3 step: the action for two env steps, the second skipped when the first ends the episode.
  // done once the time limit is reached or pen dropped, and on every later step (stepping on is
  // allowed, as DP3's demo loop does, one env step per call). A MuJoCo warning ends the episode with
  // success false and info.sim_warning set.
  EnvStep step(const std::vector<float>& action) override {
    FOREDIFF_CHECK(int64_t(action.size()) == action_dim(), "AdroitEnv::step: ", name(), " needs ",
                   action_dim(), " action values, got ", action.size());
    FOREDIFF_CHECK(!sim_->sim_warning(), "AdroitEnv::step: ", name(), " episode ended with ",
                   sim_->warning_text(), "; call reset()");
    const std::vector<double> a(action.begin(), action.end());
    EnvStep s;
    EnvStepResult r;
    for (int k = 0; k < kActionRepeat; ++k) {
      r = sim_->step(a);
      s.info.success_substeps += r.goal_achieved ? 1 : 0;
      if (r.done) break;
    }
    ++step_;
    s.observation = observe();
    s.info.success = r.goal_achieved;
    s.info.step = step_;
    s.info.sim_warning = r.sim_warning;
    s.reward = r.goal_achieved ? 1.0 : 0.0;
    s.done = r.done;
    return s;
  }

  // The DAPG expert's mean action on its state observation, clipped to [-1, 1] (what the environment
  // executes; the raw mean leaves the box in 5-22 % of components).
  std::optional<std::vector<float>> expert_action() override {
    std::vector<double> raw = expert_mean_action();
    std::vector<float> a(raw.size());
    for (size_t k = 0; k < raw.size(); ++k) a[k] = static_cast<float>(std::min(1.0, std::max(-1.0, raw[k])));
    return a;
  }
  // The unclipped mean (mjrl's evaluation action).
  std::vector<double> expert_mean_action() { return expert().mean_action(sim_->expert_obs()); }
  const DapgPolicy& expert() {
    if (!expert_) {
      const std::string dir = resolve_experts_dir(opt_.experts_dir, opt_.assets_dir);
      expert_ = std::make_unique<DapgPolicy>(expert_path(dir, sim_->spec().name));
      FOREDIFF_CHECK(expert_->obs_dim() == sim_->spec().obs_dim && expert_->action_dim() == action_dim(),
                     "adroit ", sim_->spec().name, ": expert takes ", expert_->obs_dim(),
                     " values and gives ", expert_->action_dim(), ", the task has ", sim_->spec().obs_dim,
                     " and ", action_dim());
    }
    return *expert_;
  }

  HandEnv& sim() { return *sim_; }
  mujoco::Dp3CloudCamera* camera() { return camera_.get(); }
  const mujoco::Frame& last_frame() const { return frame_; }

  std::optional<CameraCalibration> camera_calibration() const override {
    if (!camera_) return std::nullopt;
    CameraCalibration c;
    c.intrinsics = camera_->intrinsics();
    c.camera_to_world = camera_->pose();
    c.image_rows_bottom_up = true;   // DP3's unflipped render
    c.depth_rows_bottom_up = false;  // DP3's cloud generator's flipped depth
    c.crop_min = camera_->crop_min(), c.crop_max = camera_->crop_max();
    return c;
  }

  // DP3's data/img and data/depth for the current observation, from the cloud's own render, in DP3's
  // row orders (the ones camera_calibration() states): the image bottom-up as mujoco-py returns it (DP3
  // records its unflipped render), the depth top-down as DP3's cloud generator leaves it after its flip
  // (docs/adroit.md).
  std::optional<FrameRecord> frame_record() const override {
    if (frame_.depth.empty() || !render_) return std::nullopt;
    FrameRecord r;
    r.height = frame_.height, r.width = frame_.width;
    r.image.resize(frame_.rgb.size());
    r.depth = frame_.depth;
    const size_t w = size_t(frame_.width);
    for (int64_t i = 0; i < frame_.height; ++i) {
      const size_t src = size_t(frame_.height - 1 - i), dst = size_t(i);
      std::copy_n(frame_.rgb.begin() + std::ptrdiff_t(src * w * 3), w * 3,
                  r.image.begin() + std::ptrdiff_t(dst * w * 3));
    }
    return r;
  }

 private:
  EnvObservation observe() {
    EnvObservation o;
    const auto ap = sim_->agent_pos();
    o.state = Tensor<float>({HandEnv::kHandJoints});
    for (int k = 0; k < HandEnv::kHandJoints; ++k) o.state.data()[k] = static_cast<float>(ap[size_t(k)]);
    if (camera_ && render_ && !opt_.clouds) frame_ = camera_->render(sim_->scene().data());
    if (camera_ && render_ && opt_.clouds)
      o.point_cloud = camera_->point_cloud(sim_->scene().data(), opt_.num_points, &frame_);
    return o;
  }

  AdroitEnvOptions opt_;
  std::unique_ptr<HandEnv> sim_;
  std::unique_ptr<mujoco::Dp3CloudCamera> camera_;
  std::unique_ptr<DapgPolicy> expert_;
  mujoco::Frame frame_;
  bool render_ = true;
  int64_t step_ = 0;
};

// DP3's Adroit runner renders 512-point clouds.
inline constexpr int64_t kEvaluationNumPoints = 512;

inline bool is_adroit_task(const std::string& name) { return name.rfind("adroit/", 0) == 0; }

// Registers door, hammer and pen as "adroit/<task>" in forediff's env registry, reading scenes from
// assets_dir (empty: $FOREDIFF_ADROIT_ASSETS) and experts from experts_dir (resolve_experts_dir),
// both checked when an env is made or its expert first asked. Evaluations score as DP3's Adroit
// runner does (SuccessCounting::kFinalSteps).
inline void register_adroit_envs(const std::string& assets_dir = "", const std::string& experts_dir = "",
                                 Fidelity fidelity = Fidelity::dp3()) {
  for (const std::string& task : task_names()) {
    register_env(
        "adroit/" + task,
        [task, assets_dir, experts_dir, fidelity](const EnvOptions& o) -> std::unique_ptr<Env> {
          AdroitEnvOptions a;
          a.assets_dir = assets_dir;
          a.experts_dir = experts_dir;
          a.num_points = o.num_points;
          a.clouds = o.clouds;
          a.fidelity = fidelity;
          FOREDIFF_CHECK(o.noise_std == 0, "adroit/", task, ": cloud noise is not supported (noise_std ",
                         o.noise_std, ")");
          return std::make_unique<AdroitEnv>(task, a);
        },
        "adroit", "Adroit " + task + "-v0 (DP3 setup, MuJoCo " + std::string(mj_versionString()) + ")",
        kEvaluationNumPoints, SuccessCounting::kFinalSteps);
  }
}

}  // namespace adroit
}  // namespace forediff
