// MetaWorld tasks behind forediff's Env interface (envs/env.hpp) as DP3's MetaWorldEnv wrapper runs them:
// 200-step episodes, DP3's triple reset, agent_pos (9) as the state, corner2 point clouds of num_points
// xyz+rgb rows; registration under "metaworld/<task>" for make_env and the CLIs; and a batch of
// environments stepped in parallel (one MuJoCo model, data and renderer per environment).
#pragma once

#include <algorithm>
#include <array>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "forediff/core/rng.hpp"
#include "forediff/core/threading.hpp"
#include "forediff/envs/env.hpp"
#include "forediff/envs/registry.hpp"
#include "forediff/envs/metaworld/render.hpp"
#include "forediff/envs/metaworld/tasks.hpp"

namespace forediff {
namespace metaworld {

struct MetaWorldEnvOptions {
  std::string assets_dir;        // empty: $FOREDIFF_METAWORLD_ASSETS
  int64_t num_points = 512;      // 0: no clouds, no renderer (state-only, fast)
  bool clouds = true;            // false: the render's frame only, no cloud (EnvOptions::clouds)
  double noise_std = 0.0;        // Gaussian noise on cloud xyz, metres (not in DP3)
  int64_t episode_length = 200;  // DP3's MetaWorldEnv
  int64_t episodes_before = 0;   // as EnvOptions::episodes_before (reach's goal grid follows it)
  Fidelity fidelity = Fidelity::dp3();
  CloudOptions cloud;
};

class MetaWorldEnv : public Env {
 public:
  MetaWorldEnv(const std::string& task, MetaWorldEnvOptions opt = {})
      : opt_(std::move(opt)), sim_(make_task(task, opt_.assets_dir, opt_.fidelity)) {
    FOREDIFF_CHECK(opt_.num_points >= 0 && opt_.noise_std >= 0 && opt_.episode_length >= 1 &&
                       opt_.episode_length <= SawyerEnv::kMaxPathLength,
                   "MetaWorldEnv: num_points ", opt_.num_points, " and noise_std ", opt_.noise_std,
                   " must be >= 0, episode_length ", opt_.episode_length, " in [1, ", SawyerEnv::kMaxPathLength, "]");
    sim_->advance_episode_count(opt_.episodes_before);
    if (opt_.num_points > 0) renderer_ = std::make_unique<Renderer>(sim_->scene().model(), opt_.cloud);
  }

  std::string name() const override { return "metaworld/" + sim_->spec().name; }
  int64_t action_dim() const override { return 4; }
  int64_t state_dim() const override { return 9; }
  int64_t num_points() const override { return opt_.num_points; }
  int64_t max_episode_steps() const override { return opt_.episode_length; }
  void set_render_cloud(bool on) override { render_ = on; }
  // DP3's gen_demonstration_metaworld.py: run all 200 steps, keep episodes successful on >= 5 steps.
  DemoRule demo_rule() const override { return {false, 5}; }

  EnvObservation reset(uint64_t seed) override {
    seed_ = seed;
    sim_->reset(seed);
    step_ = 0;
    return observe();
  }

  // done only at episode_length (DP3 runs every episode to the end; success does not stop it).
  // A MuJoCo warning ends the episode early with success false (warning() tells why).
  EnvStep step(const std::vector<float>& action) override {
    FOREDIFF_CHECK(static_cast<int64_t>(action.size()) == 4, "MetaWorldEnv::step: ", name(),
                   " needs 4 action values, got ", action.size());
    FOREDIFF_CHECK(step_ < opt_.episode_length, "MetaWorldEnv::step: ", name(), " episode is over after ",
                   step_, " steps; call reset()");
    const StepResult r = sim_->step({action[0], action[1], action[2], action[3]});
    ++step_;
    EnvStep s;
    s.observation = observe();
    s.info.success = r.success;
    s.info.step = step_;
    s.reward = r.success ? 1.0 : 0.0;
    s.done = step_ >= opt_.episode_length || r.sim_warning;
    return s;
  }

  std::optional<std::vector<float>> expert_action() override {
    const std::array<double, 4> a = sim_->expert_action();
    return std::vector<float>{static_cast<float>(a[0]), static_cast<float>(a[1]), static_cast<float>(a[2]),
                              static_cast<float>(a[3])};
  }

  // DP3's other observation keys.
  std::array<double, 39> full_state() const { return sim_->last_obs(); }
  bool sim_warning() const { return sim_->sim_warning(); }
  SawyerEnv& sim() { return *sim_; }
  Renderer* renderer() { return renderer_.get(); }
  // The last rendered frame (rows top-down as DP3's flipped image); empty before the first render.
  const Frame& last_frame() const { return frame_; }

  // DP3's data/img, data/depth and data/full_state for the current observation. DP3 stores the colour
  // image as mujoco-py returns it (OpenGL's bottom-up rows) and the depth flipped twice (its point-cloud
  // generator flips the readout, the wrapper flips that back), so both are bottom-up; both come from the
  // cloud's own render (DP3 renders the colour image a second time, with MuJoCo's shadows and
  // reflections on: its pixels can differ slightly, its depth cannot). Without clouds: full_state only.
  // corner2 as the renderer uses it; both records' rows are bottom-up (frame_record below).
  std::optional<CameraCalibration> camera_calibration() const override {
    if (!renderer_) return std::nullopt;
    CameraCalibration c;
    c.intrinsics = renderer_->intrinsics();
    c.camera_to_world = Renderer::camera_pose();
    c.image_rows_bottom_up = c.depth_rows_bottom_up = true;
    c.crop_min = opt_.cloud.crop_min, c.crop_max = opt_.cloud.crop_max;
    return c;
  }

  std::optional<FrameRecord> frame_record() const override {
    FrameRecord r;
    const std::array<double, 39> fs = sim_->last_obs();
    r.full_state.assign(fs.begin(), fs.end());
    if (!frame_.depth.empty() && render_) {
      r.height = frame_.height, r.width = frame_.width;
      r.image.resize(frame_.rgb.size());
      r.depth.resize(frame_.depth.size());
      const size_t w = static_cast<size_t>(frame_.width);
      for (int64_t i = 0; i < frame_.height; ++i) {
        const size_t src = static_cast<size_t>(frame_.height - 1 - i), dst = static_cast<size_t>(i);
        std::copy_n(frame_.rgb.begin() + static_cast<std::ptrdiff_t>(src * w * 3), w * 3,
                    r.image.begin() + static_cast<std::ptrdiff_t>(dst * w * 3));
        std::copy_n(frame_.depth.begin() + static_cast<std::ptrdiff_t>(src * w), w,
                    r.depth.begin() + static_cast<std::ptrdiff_t>(dst * w));
      }
    }
    return r;
  }

 private:
  EnvObservation observe() {
    EnvObservation o;
    const std::array<double, 9> ap = sim_->agent_pos();
    o.state = Tensor<float>({9});
    for (int k = 0; k < 9; ++k) o.state.data()[k] = static_cast<float>(ap[k]);
    if (renderer_ && render_ && !opt_.clouds) frame_ = renderer_->render(sim_->scene().data());
    if (renderer_ && render_ && opt_.clouds) {
      o.point_cloud = renderer_->point_cloud(sim_->scene().data(), opt_.num_points, &frame_);
      if (opt_.noise_std > 0) {
        // Seeded by (seed, step) so a cloud does not depend on which earlier steps rendered.
        Generator g(seed_ * 0x9E3779B97F4A7C15ULL + static_cast<uint64_t>(step_) + 1);
        float* p = o.point_cloud.data();
        for (int64_t i = 0; i < opt_.num_points; ++i)
          for (int k = 0; k < 3; ++k) p[i * 6 + k] += static_cast<float>(opt_.noise_std * g.normal());
      }
    }
    return o;
  }

  MetaWorldEnvOptions opt_;
  std::unique_ptr<SawyerEnv> sim_;
  std::unique_ptr<Renderer> renderer_;
  Frame frame_;
  bool render_ = true;
  uint64_t seed_ = 0;
  int64_t step_ = 0;
};

// DP3's MetaWorld runner renders 512-point clouds, whatever the demonstrations were recorded with.
inline constexpr int64_t kEvaluationNumPoints = 512;

// True for "metaworld/<name>".
inline bool is_metaworld_task(const std::string& name) { return name.rfind("metaworld/", 0) == 0; }

// Registers every task as "metaworld/<name>" in forediff's env registry (envs/registry.hpp), reading
// scenes from assets_dir (empty: $FOREDIFF_METAWORLD_ASSETS, checked when an env is made).
inline void register_metaworld_envs(const std::string& assets_dir = "", Fidelity fidelity = Fidelity::dp3()) {
  for (const auto& kv : task_table()) {
    const std::string task = kv.first;
    register_env(
        "metaworld/" + task,
        [task, assets_dir, fidelity](const EnvOptions& o) -> std::unique_ptr<Env> {
          MetaWorldEnvOptions m;
          m.assets_dir = assets_dir;
          m.num_points = o.num_points;
          m.clouds = o.clouds;
          m.noise_std = o.noise_std;
          m.episodes_before = o.episodes_before;
          m.fidelity = fidelity;
          return std::make_unique<MetaWorldEnv>(task, m);
        },
        "metaworld " + kv.second.tier, "MetaWorld " + task + "-v2 (DP3 setup, MuJoCo " + mj_versionString() + ")",
        kEvaluationNumPoints);
  }
}

// A batch of environments stepped in parallel, one OpenMP worker per environment at a time (forediff's
// thread setting). Each environment owns its MuJoCo model, data and renderer, so results do not depend
// on the thread count.
class MetaWorldBatch {
 public:
  MetaWorldBatch(const std::string& task, int64_t count, MetaWorldEnvOptions opt = {}) {
    FOREDIFF_CHECK(count >= 1, "MetaWorldBatch: count ", count, " must be >= 1");
    envs_.resize(static_cast<size_t>(count));
    // Construction loads XML and builds GL contexts: done in parallel too.
    parallel_for_chunks(count, 1, [&](int64_t b, int64_t e) {
      for (int64_t i = b; i < e; ++i) envs_[static_cast<size_t>(i)] = std::make_unique<MetaWorldEnv>(task, opt);
    });
  }
  int64_t size() const { return static_cast<int64_t>(envs_.size()); }
  MetaWorldEnv& env(int64_t i) { return *envs_.at(static_cast<size_t>(i)); }

  std::vector<EnvObservation> reset(const std::vector<uint64_t>& seeds) {
    FOREDIFF_CHECK(static_cast<int64_t>(seeds.size()) == size(), "MetaWorldBatch::reset: ", seeds.size(),
                   " seeds for ", size(), " environments");
    std::vector<EnvObservation> out(seeds.size());
    parallel_for_chunks(size(), 1, [&](int64_t b, int64_t e) {
      for (int64_t i = b; i < e; ++i) out[static_cast<size_t>(i)] = envs_[static_cast<size_t>(i)]->reset(seeds[i]);
    });
    return out;
  }
  // actions[i] for environment i (each must still be inside its episode).
  std::vector<EnvStep> step(const std::vector<std::vector<float>>& actions) {
    FOREDIFF_CHECK(static_cast<int64_t>(actions.size()) == size(), "MetaWorldBatch::step: ", actions.size(),
                   " actions for ", size(), " environments");
    std::vector<EnvStep> out(actions.size());
    parallel_for_chunks(size(), 1, [&](int64_t b, int64_t e) {
      for (int64_t i = b; i < e; ++i) out[static_cast<size_t>(i)] = envs_[static_cast<size_t>(i)]->step(actions[i]);
    });
    return out;
  }
  std::vector<std::vector<float>> expert_actions() {
    std::vector<std::vector<float>> a;
    for (auto& e : envs_) a.push_back(*e->expert_action());
    return a;
  }

 private:
  std::vector<std::unique_ptr<MetaWorldEnv>> envs_;
};

}  // namespace metaworld
}  // namespace forediff
