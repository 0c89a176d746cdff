// The Adroit hand tasks (door, hammer, pen) of DP3's vendored mj_envs hand_manipulation_suite on the
// MuJoCo 2.2.2 C API: scene loading from an assets folder, the actuator gain patch, the [-1, 1] action
// mapping onto absolute joint-position targets, frame skip 5, gym's time limits and pen's early
// termination, seeded resets with upstream's distributions and draw order, the DAPG experts' state
// observations, DP3's 24-value agent_pos and DP3's goal rules. MuJoCo warnings end an episode as a
// flagged failure. Reproduces mjrl's mujoco_env.py and hand_manipulation_suite/{door,hammer,pen}_v0.py
// as DP3 vendors them (YanjieZe/3D-Diffusion-Policy, third_party/rrl-dependencies).
#pragma once

#include <mujoco/mujoco.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <initializer_list>
#include <memory>
#include <string>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/core/rng.hpp"
#include "forediff/envs/mujoco/model.hpp"

namespace forediff {
namespace adroit {

using Vec3 = mujoco::Vec3;

// Where DP3's Adroit setup departs from the intended or original behaviour. The defaults reproduce
// DP3 (so generated data and scores match its protocol); each switch gives the alternative.
struct Fidelity {
  // DP3's point-cloud code takes the pose of camera 0 ("fixed") whichever camera rendered (DP3 issue
  // #50), then its task transform: clouds in DP3's frame with DP3's crop bounds. false: the rendering
  // camera's own pose, clouds in the world frame with the crop moved into the world frame.
  bool camera_pose_of_fixed_camera = true;
  // DP3's modified goals (door hinge > 1.4; pen orientation only). false: the original mj_envs goals
  // (hinge >= 1.35; pen also within 0.075 of eps_ball), which DAPG's paper scores against.
  bool dp3_goals = true;

  static Fidelity dp3() { return Fidelity{}; }
  static Fidelity corrected() { return Fidelity{false, false}; }
};

// The assets folder: `dir` if given, else $FOREDIFF_ADROIT_ASSETS; it must hold mj_envs' scene tree
// (mj_envs/hand_manipulation_suite/assets/ and dependencies/Adroit/resources/, the layout the XMLs'
// include, meshdir and texturedir paths expect). The error names the folder and what is missing.
inline std::string resolve_assets_dir(const std::string& dir) {
  std::string d = dir;
  if (d.empty()) {
    const char* env = std::getenv("FOREDIFF_ADROIT_ASSETS");
    if (env) d = env;
  }
  FOREDIFF_CHECK(
      !d.empty(),
      "adroit: no assets folder given; pass --assets DIR (the folder holding "
      "mj_envs/hand_manipulation_suite/assets/ and dependencies/Adroit/) or set FOREDIFF_ADROIT_ASSETS");
  FOREDIFF_CHECK(mujoco::is_dir(d), "adroit: assets folder '", d, "' does not exist or is not a folder");
  for (const char* sub : {"mj_envs/hand_manipulation_suite/assets", "dependencies/Adroit/resources"})
    FOREDIFF_CHECK(mujoco::is_dir(d + "/" + sub), "adroit: assets folder '", d, "' has no ", sub,
                   "/ subfolder; expected DP3's mj_envs scene tree");
  return d;
}

// The experts folder (door.safetensors, hammer.safetensors, pen.safetensors): `dir` if given, else
// $FOREDIFF_ADROIT_EXPERTS, else the folder "experts" beside the assets folder.
inline std::string resolve_experts_dir(const std::string& dir, const std::string& assets_dir) {
  if (!dir.empty()) return dir;
  const char* env = std::getenv("FOREDIFF_ADROIT_EXPERTS");
  if (env && *env) return env;
  return resolve_assets_dir(assets_dir) + "/../experts";
}

inline std::string expert_path(const std::string& experts_dir, const std::string& task) {
  const std::string p = experts_dir + "/" + task + ".safetensors";
  FOREDIFF_CHECK(mujoco::is_file(p), "adroit: expert file '", p,
                 "' is missing (pass --experts DIR or set "
                 "FOREDIFF_ADROIT_EXPERTS to the folder of hand_dapg's policies as safetensors)");
  return p;
}

// One environment step's outcome (upstream's env.step: done and info.goal_achieved).
struct EnvStepResult {
  bool goal_achieved = false;
  bool done = false;         // the time limit is reached or (pen) the pen dropped; stays true after
  bool sim_warning = false;  // a MuJoCo warning happened in this episode: the episode is a flagged failure
};

// What a task declares once.
struct TaskSpec {
  std::string name;      // "door", "hammer", "pen"
  std::string xml;       // file under mj_envs/hand_manipulation_suite/assets/
  int time_limit = 200;  // gym's max_episode_steps, env steps
  int arm_joints = 0;    // qpos entries before the 24 hand joints (agent_pos starts after them)
  int obs_dim = 0;       // the expert's observation
  std::string camera;    // the camera DP3 renders
};

// The common machinery. Not thread-safe; one instance per worker.
class HandEnv {
 public:
  static constexpr int kFrameSkip = 5;
  static constexpr int kHandJoints = 24;
  // A guard on env steps per episode (DP3's demo loop steps pen past its time limit, to 100 DP3 steps).
  static constexpr int kMaxEnvSteps = 1000;

  HandEnv(TaskSpec spec, const std::string& assets_dir, Fidelity fidelity)
      : spec_(std::move(spec)), fid_(fidelity), scene_(scene_path(assets_dir, spec_.xml), "adroit") {
    mjModel* m = scene_.model();
    FOREDIFF_CHECK(m->nq == m->nv && m->nq >= spec_.arm_joints + kHandJoints, "adroit: ", scene_.path(),
                   " has nq ", m->nq, " and nv ", m->nv, ", expected equal counts of 1-DoF joints");
    patch_actuator_gains();
    act_mid_.resize(size_t(m->nu));
    act_rng_.resize(size_t(m->nu));
    for (int i = 0; i < m->nu; ++i) {
      const double lo = m->actuator_ctrlrange[2 * i], hi = m->actuator_ctrlrange[2 * i + 1];
      act_mid_[size_t(i)] = 0.5 * (lo + hi);
      act_rng_[size_t(i)] = 0.5 * (hi - lo);
    }
    mj_forward(m, scene_.data());
  }
  virtual ~HandEnv() = default;

  static std::string scene_path(const std::string& assets_dir, const std::string& xml) {
    const std::string dir = resolve_assets_dir(assets_dir);
    const std::string p = dir + "/mj_envs/hand_manipulation_suite/assets/" + xml;
    FOREDIFF_CHECK(mujoco::is_file(p), "adroit: scene file '", p, "' is missing from assets folder '", dir,
                   "'");
    return p;
  }

  const TaskSpec& spec() const { return spec_; }
  const Fidelity& fidelity() const { return fid_; }
  mujoco::Scene& scene() { return scene_; }
  const mujoco::Scene& scene() const { return scene_; }
  int action_dim() const { return scene_.model()->nu; }
  int64_t env_steps() const { return env_steps_; }
  bool sim_warning() const { return sim_warning_; }
  const std::string& warning_text() const { return warning_text_; }

  // mjrl's reset: mj_resetData, mj_forward, then the task's reset_model with draws from `seed`
  // (upstream seeds numpy from OS entropy once; here every episode's draws follow from its seed).
  void reset(uint64_t seed) {
    rng_ = Generator(seed);
    mj_resetData(scene_.model(), scene_.data());
    mj_forward(scene_.model(), scene_.data());
    reset_task();
    env_steps_ = 0;
    sim_warning_ = false;
    warning_text_.clear();
  }

  // One env step: a clipped to [-1, 1], ctrl = act_mid + a * act_rng, kFrameSkip substeps. After a
  // MuJoCo warning nothing more is simulated: goal false, done and sim_warning true.
  EnvStepResult step(const std::vector<double>& action) {
    mjModel* m = scene_.model();
    mjData* d = scene_.data();
    FOREDIFF_CHECK(int(action.size()) == m->nu, "adroit ", spec_.name, ": step needs ", m->nu,
                   " action values, got ", action.size());
    FOREDIFF_CHECK(env_steps_ < kMaxEnvSteps, "adroit ", spec_.name, ": episode ran past ", kMaxEnvSteps,
                   " env steps; call reset()");
    EnvStepResult r;
    for (double a : action)
      if (!std::isfinite(a) && !sim_warning_) set_warning("non-finite action");
    if (!sim_warning_) {
      for (int i = 0; i < m->nu; ++i)
        d->ctrl[i] =
            act_mid_[size_t(i)] + std::min(1.0, std::max(-1.0, action[size_t(i)])) * act_rng_[size_t(i)];
      const std::string what = mujoco::step_checked(m, d, kFrameSkip);
      if (!what.empty()) set_warning(what);
    }
    ++env_steps_;
    r.sim_warning = sim_warning_;
    if (sim_warning_) {
      r.done = true;
      return r;
    }
    r.goal_achieved = goal_achieved();
    r.done = env_steps_ >= spec_.time_limit || terminated();
    return r;
  }

  // DP3's agent_pos: the 24 hand joints WRJ1 ... THJ0.
  std::array<double, kHandJoints> agent_pos() const {
    std::array<double, kHandJoints> a{};
    for (int k = 0; k < kHandJoints; ++k) a[size_t(k)] = scene_.data()->qpos[spec_.arm_joints + k];
    return a;
  }

  // What the task defines.
  // The DAPG expert's observation (get_obs of the task's _v0.py).
  virtual std::vector<double> expert_obs() const = 0;
  // info.goal_achieved (DP3's rule, or the original with Fidelity::dp3_goals false).
  virtual bool goal_achieved() const = 0;
  // An early end of the episode (pen: dropped).
  virtual bool terminated() const { return false; }

 protected:
  // reset_model() after mj_resetData and mj_forward: state and draws.
  virtual void reset_task() = 0;

  double uniform(double lo, double hi) { return lo + (hi - lo) * rng_.uniform_double(); }
  // One coordinate (axis 0, 1, 2: x, y, z) of a body's model position that a reset draws from [lo, hi).
  struct BodyPositionDraw {
    int body, axis;
    double lo, hi;
  };
  // The tasks' reset noise: each draw in the order given, into the model's body positions, then
  // mj_forward (the task's reset_model).
  void draw_body_positions(std::initializer_list<BodyPositionDraw> draws) {
    for (const BodyPositionDraw& d : draws)
      scene_.model()->body_pos[3 * d.body + d.axis] = uniform(d.lo, d.hi);
    mj_forward(scene_.model(), scene_.data());
  }
  void zero_state_and_forward() {
    mjData* d = scene_.data();
    for (int i = 0; i < scene_.model()->nq; ++i) d->qpos[i] = 0;  // init_qpos: qpos0, all zeros here
    for (int i = 0; i < scene_.model()->nv; ++i) d->qvel[i] = 0;
    mj_forward(scene_.model(), d);
  }
  double qpos(int i) const { return scene_.data()->qpos[i]; }
  double qvel(int i) const { return scene_.data()->qvel[i]; }
  static void append(std::vector<double>& o, const Vec3& v) { o.insert(o.end(), v.begin(), v.end()); }

  TaskSpec spec_;
  Fidelity fid_;
  mujoco::Scene scene_;
  Generator rng_{0};

 private:
  // The per-env patch of the hand's servos (rows A_WRJ1..A_WRJ0: gain 10, bias (0, -10, 0); rows
  // A_FFJ3..A_THJ0: gain 1, bias (0, -1, 0)); DP3's XMLs already compile to these values.
  void patch_actuator_gains() {
    mjModel* m = scene_.model();
    auto rows = [&](const char* first, const char* last, double gain) {
      const int a = scene_.actuator(first), b = scene_.actuator(last);
      FOREDIFF_CHECK(a <= b, "adroit: ", scene_.path(), ": actuator ", first, " comes after ", last);
      for (int i = a; i <= b; ++i) {
        for (int k = 0; k < 3; ++k) m->actuator_gainprm[i * mjNGAIN + k] = k == 0 ? gain : 0;
        for (int k = 0; k < 3; ++k) m->actuator_biasprm[i * mjNBIAS + k] = k == 1 ? -gain : 0;
      }
    };
    rows("A_WRJ1", "A_WRJ0", 10);
    rows("A_FFJ3", "A_THJ0", 1);
  }

  void set_warning(const std::string& what) {
    sim_warning_ = true;
    warning_text_ =
        "adroit " + spec_.name + ": MuJoCo warning at env step " + std::to_string(env_steps_) + ": " + what;
  }

  std::vector<double> act_mid_, act_rng_;
  int64_t env_steps_ = 0;
  bool sim_warning_ = false;
  std::string warning_text_;
};

}  // namespace adroit
}  // namespace forediff
