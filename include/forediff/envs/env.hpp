// The Gym-like environment interface of forediff: reset(seed) -> observation, step(action) ->
// observation, reward, done, info. Implement Env to plug in an environment of your own and register it
// by name with register_env (envs/registry.hpp).
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "forediff/core/tensor.hpp"
#include "forediff/envs/camera_calibration.hpp"
#include "forediff/envs/success_counting.hpp"

namespace forediff {

// One observation. point_cloud: [num_points, 6] float (xyz metres in the world frame, rgb 0..255), or
// undefined when the environment was made with num_points = 0 or clouds = false, or cloud rendering is
// switched off.
// state: [state_dim] float; for the built-in tasks DP3's MetaWorld agent_pos (9 values).
struct EnvObservation {
  Tensor<float> point_cloud;
  Tensor<float> state;
};

// What DP3's demonstration script records beside the cloud and agent_pos, for environments that have it:
// the camera image and depth behind the current observation's cloud and the simulator's full state.
struct FrameRecord {
  int64_t height = 0, width = 0;
  std::vector<uint8_t> image;    // height * width * 3 (rows as DP3 stores data/img)
  std::vector<float> depth;      // height * width, metres (rows as DP3 stores data/depth)
  std::vector<float> full_state; // MetaWorld: its 39-value observation
};

struct EnvInfo {
  bool success = false;  // the task's success rule holds in the state after this step
  int64_t step = 0;      // steps taken since reset
  // Environments that repeat an action over several simulator steps (DP3's Adroit wrapper): how many
  // of them met the success rule. Others leave it 0 (DemoRule::count_success_substeps is off for them).
  int64_t success_substeps = 0;
  // A simulator warning ended the episode: a flagged failure, never kept as a demonstration.
  bool sim_warning = false;
};

struct EnvStep {
  EnvObservation observation;
  double reward = 0;  // built-in tasks: 1 when the success rule holds, else 0
  bool done = false;  // success, or the episode reached max_episode_steps
  EnvInfo info;
};

// Options every registered factory receives. num_points 0: no clouds (state-only, fastest).
struct EnvOptions {
  int64_t num_points = 512;
  double noise_std = 0.0;  // Gaussian noise on cloud xyz, metres
  // The environment starts as one that has already run this many episodes. DP3's runner reuses one
  // environment for all episodes of an evaluation, and where resets depend on that history (MetaWorld
  // reach's goal grid follows the reset count) episode i of an evaluation differs from a fresh
  // environment's first; environments whose resets depend only on the seed ignore it.
  int64_t episodes_before = 0;
  // false: environments that render (num_points > 0) render each observation's frame (frame_record) but
  // compute no cloud from it, for a policy that observes the camera image only; the frame is the one
  // the cloud would have come from.
  bool clouds = true;
};

// An environment. Deterministic: the same seed and actions give the same observations and rewards.
class Env {
 public:
  virtual ~Env() = default;
  virtual std::string name() const = 0;
  virtual EnvObservation reset(uint64_t seed) = 0;
  // action has action_dim() values; the built-in tasks clip each to [-1, 1].
  virtual EnvStep step(const std::vector<float>& action) = 0;
  virtual int64_t action_dim() const = 0;
  virtual int64_t state_dim() const = 0;
  virtual int64_t num_points() const = 0;
  virtual int64_t max_episode_steps() const = 0;
  // The scripted expert's action for the current state, where the environment has one.
  virtual std::optional<std::vector<float>> expert_action() { return std::nullopt; }
  // Switches point-cloud rendering of the following observations off (cheap steps) or back on.
  // Clouds depend only on the seed, the step index and the scene, not on which steps rendered.
  virtual void set_render_cloud(bool) {}

  // How demonstrations of this environment are recorded. The built-in tasks stop at the first success;
  // DP3's MetaWorld script runs every episode to its end and keeps those successful on at least 5 steps.
  struct DemoRule {
    bool stop_at_first_success = true;
    int64_t min_success_steps = 1;
    // Count EnvInfo::success_substeps towards min_success_steps instead of successful steps.
    bool count_success_substeps = false;
    // > 0: every demonstration runs this many steps, stepping on after done (DP3's Adroit script runs
    // pen to 100 steps past its 50-step limit); 0: until done or max_episode_steps.
    int64_t episode_steps = 0;
  };
  virtual DemoRule demo_rule() const { return {}; }
  // The record of the current observation (FrameRecord), where the environment keeps one; the built-in
  // tasks do not.
  virtual std::optional<FrameRecord> frame_record() const { return std::nullopt; }
  // The calibration of the frame records' camera, where the environment keeps records.
  virtual std::optional<CameraCalibration> camera_calibration() const { return std::nullopt; }
};

using EnvFactory = std::function<std::unique_ptr<Env>(const EnvOptions&)>;

struct EnvEntry {
  EnvFactory factory;
  std::string tier;         // "easy", "medium", "hard" or anything a user chooses
  std::string description;  // one line
  // The cloud size the benchmark evaluates policies on, where its protocol fixes one (DP3's MetaWorld
  // runner renders 512 points whatever the training clouds had); absent: the policy's training size.
  std::optional<int64_t> evaluation_num_points;
  // The success rule the benchmark's runner scores with (DP3's Adroit runner: kFinalSteps); absent:
  // DP3's MultiStepWrapper rule, kLastObservedSteps.
  std::optional<SuccessCounting> evaluation_success_counting;
};

}  // namespace forediff
