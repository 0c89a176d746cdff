// The common Sawyer machinery of MetaWorld v2 (DP3's fork) on the MuJoCo 2.2.2 C API: scene loading from
// an assets_v2 folder, the mocap weld fix, 4-D mocap end-effector actions, 5 substeps per step, the hand
// reset ritual, the 39-value state observation, DP3's 9-value agent_pos, and MuJoCo warnings turned into
// a flagged failed episode. Tasks (tasks.hpp) subclass SawyerEnv. Reproduces mujoco_env.py and
// sawyer_xyz/sawyer_xyz_env.py of DP3's fork (third_party/Metaworld, xwz-z/ForeDiffusion 5c3362e6a475).
#pragma once

#include <mujoco/mujoco.h>

#include <array>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <memory>
#include <string>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/core/rng.hpp"
#include "forediff/envs/mujoco/model.hpp"

namespace forediff {
namespace metaworld {

using Vec3 = mujoco::Vec3;

inline Vec3 operator+(const Vec3& a, const Vec3& b) { return {a[0] + b[0], a[1] + b[1], a[2] + b[2]}; }
inline Vec3 operator-(const Vec3& a, const Vec3& b) { return {a[0] - b[0], a[1] - b[1], a[2] - b[2]}; }
inline Vec3 operator*(double s, const Vec3& a) { return {s * a[0], s * a[1], s * a[2]}; }
inline double norm3(const Vec3& a) { return std::sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]); }
inline double norm_xy(const Vec3& a, const Vec3& b) { return std::hypot(a[0] - b[0], a[1] - b[1]); }

// Where DP3's fork of MetaWorld behaves oddly. The defaults reproduce the published setup (so generated
// data matches DP3 / ForeDiffusion); corrected() switches every one to the intended behaviour.
struct Fidelity {
  // Basketball: _set_obj_xyz writes qpos[9:12] (arm joints j2..j4, since the ball's freejoint comes
  // first in that XML) so the ball never moves from its XML pose; false writes the ball's own qpos.
  bool basketball_qpos_offset = true;
  // Reach: the goal is a 10x10x10 grid point picked by the reset count, not the uniform draw.
  bool reach_goal_grid = true;
  // DP3's wrapper resets as reset(); reset_model(); reset(): three draws, the last defines the state.
  bool triple_reset = true;
  // The first observation is stale as in DP3: obs[18:36] holds the previous _get_obs() state (the
  // second draw's with the triple reset), the drawer's reset obs predates its body move, and the t=0
  // cloud shows target sites at their XML pose. false: prev = curr at reset, forward after body edits,
  // target sites written at reset.
  bool stale_first_frame = true;
  // Stick-push's success references touching_object without calling it (always true); false requires
  // both finger pads to touch the stick.
  bool stick_push_always_touching = true;
  // Expert actions are returned unclipped, as DP3's demo zarr stores them; true clips them to [-1, 1].
  bool clip_expert_actions = false;

  static Fidelity dp3() { return Fidelity{}; }
  static Fidelity corrected() { return Fidelity{false, false, false, false, false, true}; }
};

// The assets folder: `dir` if given, else $FOREDIFF_METAWORLD_ASSETS. Checked to look like MetaWorld's
// envs/assets_v2 (sawyer_xyz/, objects/, scene/); the error names the folder and what is missing.
inline std::string resolve_assets_dir(const std::string& dir) {
  std::string d = dir;
  if (d.empty()) {
    const char* env = std::getenv("FOREDIFF_METAWORLD_ASSETS");
    if (env) d = env;
  }
  FOREDIFF_CHECK(!d.empty(), "metaworld: no assets folder given; pass --assets DIR (MetaWorld's "
                 "metaworld/envs/assets_v2) or set FOREDIFF_METAWORLD_ASSETS");
  FOREDIFF_CHECK(mujoco::is_dir(d), "metaworld: assets folder '", d, "' does not exist or is not a folder");
  for (const char* sub : {"sawyer_xyz", "objects", "scene"}) {
    FOREDIFF_CHECK(mujoco::is_dir(d + "/" + sub), "metaworld: assets folder '", d, "' has no ", sub,
                   "/ subfolder; expected MetaWorld's metaworld/envs/assets_v2");
  }
  return d;
}

// The path of a task's scene file in the assets folder (resolve_assets_dir), checked to exist.
inline std::string scene_path(const std::string& assets_dir, const std::string& xml_name) {
  const std::string dir = resolve_assets_dir(assets_dir);
  const std::string path = dir + "/sawyer_xyz/" + xml_name;
  FOREDIFF_CHECK(mujoco::is_file(path), "metaworld: scene file '", path, "' is missing from assets folder '", dir,
                 "'");
  return path;
}

// A compiled MetaWorld scene (envs/mujoco/model.hpp), one per environment.
class Scene : public mujoco::Scene {
 public:
  Scene(const std::string& assets_dir, const std::string& xml_name)
      : mujoco::Scene(scene_path(assets_dir, xml_name), "metaworld") {}
};

// One environment step's result in MetaWorld terms.
struct StepResult {
  std::array<double, 39> obs{};
  bool success = false;
  bool sim_warning = false;  // a MuJoCo warning happened in this episode: the episode is a flagged failure
  std::string warning_text;
};

// Everything a task declares once.
struct TaskSpec {
  std::string name;       // e.g. "push"
  std::string xml;        // file under sawyer_xyz/
  Vec3 hand_low{-0.5, 0.40, 0.05};
  Vec3 hand_high{0.5, 1.0, 0.5};
  Vec3 hand_init{0.0, 0.6, 0.2};
  std::array<double, 6> rand_low{};  // _random_reset_space: obj xyz | goal xyz
  std::array<double, 6> rand_high{};
};

// The Sawyer base environment. Not thread-safe; one instance per worker.
class SawyerEnv {
 public:
  static constexpr int kFrameSkip = 5;
  static constexpr double kActionScale = 0.01;
  static constexpr int kMaxPathLength = 500;  // MetaWorld's guard; DP3 episodes end at 200

  SawyerEnv(TaskSpec spec, const std::string& assets_dir, Fidelity fidelity)
      : spec_(std::move(spec)), fid_(fidelity), scene_(assets_dir, spec_.xml) {
    mjModel* m = scene_.model();
    hand_ = scene_.body("hand");
    right_ee_ = scene_.site("rightEndEffector");
    left_ee_ = scene_.site("leftEndEffector");
    const int mocap_body = scene_.body("mocap");
    mocap_ = m->body_mocapid[mocap_body];
    FOREDIFF_CHECK(mocap_ >= 0, "metaworld: body 'mocap' in ", scene_.path(), " is not a mocap body");
    FOREDIFF_CHECK(m->nu == 2, "metaworld: ", scene_.path(), " has ", m->nu, " actuators, expected the 2 gripper ones");
    goal_site_ = mj_name2id(m, mjOBJ_SITE, "goal");
    reset_mocap_welds();
  }
  virtual ~SawyerEnv() = default;

  const TaskSpec& spec() const { return spec_; }
  const Fidelity& fidelity() const { return fid_; }
  Scene& scene() { return scene_; }
  const Scene& scene() const { return scene_; }
  int64_t path_length() const { return path_length_; }
  bool sim_warning() const { return sim_warning_; }
  const std::array<double, 39>& last_obs() const { return last_obs_; }
  Vec3 target_pos() const { return target_pos_live(); }

  // MetaWorld's one-time construction of a goal-observable env: one reset (its draw uses `seed`).
  void construct(uint64_t seed) {
    rng_ = Generator(seed);
    reset_once();
    constructed_ = true;
  }

  // Puts the reset count where `episodes` episode resets would have left it, as if this environment had
  // run them (DP3 reuses one environment for an evaluation; reach's goal grid reads the count).
  void advance_episode_count(int64_t episodes) {
    FOREDIFF_CHECK(episodes >= 0, "metaworld ", spec_.name, ": episodes to advance must be >= 0, got ", episodes);
    num_resets_ += episodes * (fid_.triple_reset ? 3 : 1);
  }

  // A DP3 episode reset: seeded draws (three resets with Fidelity::triple_reset). Returns the 39-d obs.
  const std::array<double, 39>& reset(uint64_t seed) {
    if (!constructed_) construct(seed ^ 0x9E3779B97F4A7C15ULL);
    rng_ = Generator(seed);
    sim_warning_ = false;
    warning_text_.clear();
    if (fid_.triple_reset) {
      reset_once();
      reset_model_and_obs();
      reset_once();
    } else {
      reset_once();
    }
    if (!fid_.stale_first_frame) {
      prev_curr_ = curr_obs();
      last_obs_ = make_obs(prev_curr_);
      write_target_sites();
    }
    return last_obs_;
  }

  // One MetaWorld step: xyz clipped and scaled onto the mocap, gripper [a3, -a3], 5 substeps, target
  // sites written for rendering, obs and success. After a MuJoCo warning the episode is over: the last
  // stable obs comes back with success false and sim_warning set.
  StepResult step(const std::array<double, 4>& action) {
    StepResult r;
    FOREDIFF_CHECK(path_length_ < kMaxPathLength, "metaworld step: ", spec_.name, " ran past max_path_length ",
                   kMaxPathLength, "; call reset()");
    for (double a : action) {
      if (!std::isfinite(a)) {
        set_warning("non-finite action");
        break;
      }
    }
    if (!sim_warning_) {
      set_xyz_action(action);
      const double g = action[3];
      do_simulation(g, -g);
    }
    ++path_length_;
    if (sim_warning_) {
      r.obs = last_obs_;
      r.success = false;
      r.sim_warning = true;
      r.warning_text = warning_text_;
      return r;
    }
    write_target_sites();
    last_obs_ = get_obs();
    r.obs = last_obs_;
    r.success = success(last_obs_);
    return r;
  }

  // The task's scripted expert (MetaWorld's Sawyer<Task>V2Policy) for a 39-d obs: 4 values, unclipped
  // unless Fidelity::clip_expert_actions.
  std::array<double, 4> expert_action(const std::array<double, 39>& obs) const {
    std::array<double, 4> a = policy(obs);
    if (fid_.clip_expert_actions)
      for (double& v : a) v = std::min(1.0, std::max(-1.0, v));
    return a;
  }
  std::array<double, 4> expert_action() const { return expert_action(last_obs_); }

  // DP3's agent_pos: hand body origin, right and left finger sites, world frame.
  std::array<double, 9> agent_pos() const {
    const Vec3 h = scene_.xpos(hand_), r = scene_.site_xpos(right_ee_), l = scene_.site_xpos(left_ee_);
    return {h[0], h[1], h[2], r[0], r[1], r[2], l[0], l[1], l[2]};
  }
  Vec3 tcp_center() const { return 0.5 * (scene_.site_xpos(right_ee_) + scene_.site_xpos(left_ee_)); }
  Vec3 hand_pos() const { return scene_.xpos(hand_); }

  // Whether the last successful evaluation held (recomputed from the current obs).
  bool success_now() const { return !sim_warning_ && success(last_obs_); }

 protected:
  // ---- what a task defines ----
  // The task's reset_model() body after _reset_hand(): draws with rand_vec(), poses objects.
  virtual void reset_task() = 0;
  // obj_pad: up to 2 objects' [pos(3), quat(4)], zero-padded to 14.
  virtual std::array<double, 14> object_obs() const = 0;
  virtual bool success(const std::array<double, 39>& obs) const = 0;
  virtual std::array<double, 4> policy(const std::array<double, 39>& obs) const = 0;
  // _target_site_config: (site id, position) written into site_xpos after each step (render only).
  virtual std::vector<std::pair<int, Vec3>> target_sites() const {
    if (goal_site_ >= 0) return {{goal_site_, target_pos_}};
    return {};
  }
  // _target_pos as the obs reads it (some tasks' goal is a live view of a site or body).
  virtual Vec3 target_pos_live() const { return target_pos_; }

  // ---- helpers for tasks ----
  std::array<double, 6> rand_vec() {
    std::array<double, 6> v;
    for (int i = 0; i < 6; ++i) {
      // numpy's uniform(low, high) = low + (high - low) * u, also when low > high (disassemble's x).
      v[i] = spec_.rand_low[i] + (spec_.rand_high[i] - spec_.rand_low[i]) * rng_.uniform_double();
    }
    return v;
  }
  // Draws until the object and goal xy are at least r apart.
  std::array<double, 6> rand_vec_apart(double r) {
    std::array<double, 6> v = rand_vec();
    while (std::hypot(v[0] - v[3], v[1] - v[4]) < r) v = rand_vec();
    return v;
  }
  // MetaWorld's _set_obj_xyz for the object `body`'s freejoint: qpos xyz, 6 qvel zero, then forward.
  void set_obj_xyz(const std::string& body, const Vec3& p) {
    const int j = scene_.body_joint(body);
    set_qpos_xyz(scene_.model()->jnt_qposadr[j], scene_.model()->jnt_dofadr[j], p);
  }
  void set_qpos_xyz(int qadr, int dadr, const Vec3& p) {
    mjData* d = scene_.data();
    for (int k = 0; k < 3; ++k) d->qpos[qadr + k] = p[k];
    for (int k = 0; k < 6; ++k) d->qvel[dadr + k] = 0;
    mj_forward(scene_.model(), d);
  }
  static std::array<double, 4> quat_wxyz(const mjData* d, int body) {
    return {d->xquat[4 * body], d->xquat[4 * body + 1], d->xquat[4 * body + 2], d->xquat[4 * body + 3]};
  }
  // scipy Rotation.from_matrix(xmat).as_quat(): xyzw, scalar last, w >= 0.
  static std::array<double, 4> quat_xyzw_from_mat(const mjtNum* xmat) {
    mjtNum q[4];
    mju_mat2Quat(q, xmat);
    if (q[0] < 0)
      for (auto& v : q) v = -v;
    return {q[1], q[2], q[3], q[0]};
  }
  static std::array<double, 14> pad_objects(const Vec3& p, const std::array<double, 4>& q) {
    std::array<double, 14> o{};
    for (int k = 0; k < 3; ++k) o[k] = p[k];
    for (int k = 0; k < 4; ++k) o[3 + k] = q[k];
    return o;
  }
  static std::array<double, 14> pad_objects(const Vec3& p, const std::array<double, 4>& q, const Vec3& p2,
                                            const std::array<double, 4>& q2) {
    std::array<double, 14> o = pad_objects(p, q);
    for (int k = 0; k < 3; ++k) o[7 + k] = p2[k];
    for (int k = 0; k < 4; ++k) o[10 + k] = q2[k];
    return o;
  }
  // Both finger pads in contact with a geom of `body` with a positive normal force (touching_object).
  bool touching_body(int body) const {
    const mjModel* m = scene_.model();
    const mjData* d = scene_.data();
    const int lp = mj_name2id(m, mjOBJ_GEOM, "leftpad_geom"), rp = mj_name2id(m, mjOBJ_GEOM, "rightpad_geom");
    bool l = false, r = false;
    for (int i = 0; i < d->ncon; ++i) {
      const mjContact& c = d->contact[i];
      int other;
      if (m->geom_bodyid[c.geom1] == body) other = c.geom2;
      else if (m->geom_bodyid[c.geom2] == body) other = c.geom1;
      else continue;
      mjtNum f[6];
      mj_contactForce(m, d, i, f);
      if (f[0] <= 0) continue;
      if (other == lp) l = true;
      if (other == rp) r = true;
    }
    return l && r;
  }

  static Vec3 obs_hand(const std::array<double, 39>& o) { return {o[0], o[1], o[2]}; }
  static Vec3 obs_obj(const std::array<double, 39>& o) { return {o[4], o[5], o[6]}; }
  static Vec3 obs_obj2(const std::array<double, 39>& o) { return {o[11], o[12], o[13]}; }
  static Vec3 obs_goal(const std::array<double, 39>& o) { return {o[36], o[37], o[38]}; }
  // move(from, to, p) of MetaWorld's policies: p * (to - from), unclipped.
  static std::array<double, 4> move(const Vec3& from, const Vec3& to, double p, double grab) {
    const Vec3 d = p * (to - from);
    return {d[0], d[1], d[2], grab};
  }

  int64_t num_resets() const { return num_resets_; }
  bool forward_after_body_edit() const { return !fid_.stale_first_frame; }

  TaskSpec spec_;
  Fidelity fid_;
  Scene scene_;
  Generator rng_{0};
  Vec3 target_pos_{0, 0, 0};
  int goal_site_ = -1;

 private:
  // MetaWorld's reset_mocap_welds, in MuJoCo 2.2.2's layout: eq_data rows are mjNEQDATA = 11 wide,
  // anchor(3) relpos(3) relquat(4) torquescale(1). MetaWorld writes [0,0,0,1,0,0,0] for the 2.1 layout
  // (relpos, relquat); the same numbers in 2.2.2's first 7 slots break the weld (even the scripted
  // expert then fails every push episode).
  void reset_mocap_welds() {
    mjModel* m = scene_.model();
    static_assert(mjNEQDATA == 11, "MuJoCo's weld eq_data layout changed; re-check the weld values below");
    const mjtNum weld[mjNEQDATA] = {0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1};
    for (int i = 0; i < m->neq; ++i) {
      if (m->eq_type[i] != mjEQ_WELD) continue;
      for (int k = 0; k < mjNEQDATA; ++k) m->eq_data[i * mjNEQDATA + k] = weld[k];
    }
    mj_forward(m, scene_.data());
  }

  void set_mocap(const Vec3& p) {
    mjData* d = scene_.data();
    for (int k = 0; k < 3; ++k) d->mocap_pos[3 * mocap_ + k] = p[k];
    // MetaWorld's [1, 0, 1, 0], normalised as MuJoCo uses it.
    const double h = std::sqrt(0.5);
    d->mocap_quat[4 * mocap_ + 0] = h;
    d->mocap_quat[4 * mocap_ + 1] = 0;
    d->mocap_quat[4 * mocap_ + 2] = h;
    d->mocap_quat[4 * mocap_ + 3] = 0;
  }

  void set_xyz_action(const std::array<double, 4>& action) {
    const mjData* d = scene_.data();
    Vec3 p;
    for (int k = 0; k < 3; ++k) {
      const double a = std::min(1.0, std::max(-1.0, action[k]));
      const double v = d->mocap_pos[3 * mocap_ + k] + a * kActionScale;
      p[k] = std::min(spec_.hand_high[k], std::max(spec_.hand_low[k], v));
    }
    set_mocap(p);
  }

  // Gripper ctrl as given (the engine clamps to ctrlrange), then kFrameSkip mj_step (a warning ends the
  // episode).
  void do_simulation(double c0, double c1) {
    mjModel* m = scene_.model();
    mjData* d = scene_.data();
    d->ctrl[0] = c0;
    d->ctrl[1] = c1;
    const std::string what = mujoco::step_checked(m, d, kFrameSkip);
    if (!what.empty()) set_warning(what);
  }

  void set_warning(const std::string& what) {
    sim_warning_ = true;
    warning_text_ = "metaworld " + spec_.name + ": MuJoCo warning at step " + std::to_string(path_length_) +
                    ": " + what;
  }

  // _reset_hand: 50 x (mocap to hand_init, gripper open, 5 substeps).
  void reset_hand() {
    for (int i = 0; i < 50; ++i) {
      set_mocap(spec_.hand_init);
      do_simulation(-1, 1);
    }
  }

  // reset_model(): hand ritual, task draw, obs (updates prev_curr like every _get_obs call).
  void reset_model_and_obs() {
    reset_hand();
    reset_task();
    ++num_resets_;
    last_obs_ = get_obs();
  }
  // MujocoEnv.reset(): mj_resetData (no forward), path length 0, reset_model().
  void reset_once() {
    mj_resetData(scene_.model(), scene_.data());
    path_length_ = 0;
    reset_model_and_obs();
  }

  std::array<double, 18> curr_obs() const {
    std::array<double, 18> c{};
    const Vec3 h = scene_.xpos(hand_);
    for (int k = 0; k < 3; ++k) c[k] = h[k];
    const Vec3 gap = scene_.site_xpos(right_ee_) - scene_.site_xpos(left_ee_);
    c[3] = std::min(1.0, std::max(0.0, norm3(gap) / 0.1));
    const std::array<double, 14> o = object_obs();
    for (int k = 0; k < 14; ++k) c[4 + k] = o[k];
    return c;
  }
  std::array<double, 39> make_obs(const std::array<double, 18>& curr) const {
    std::array<double, 39> o{};
    for (int k = 0; k < 18; ++k) o[k] = curr[k];
    for (int k = 0; k < 18; ++k) o[18 + k] = prev_curr_[k];
    const Vec3 g = target_pos_live();
    for (int k = 0; k < 3; ++k) o[36 + k] = g[k];
    return o;
  }
  // _get_obs: [curr, prev_curr, goal]; prev_curr becomes curr.
  std::array<double, 39> get_obs() {
    const std::array<double, 18> c = curr_obs();
    std::array<double, 39> o = make_obs(c);
    prev_curr_ = c;
    return o;
  }
  void write_target_sites() {
    mjData* d = scene_.data();
    for (const auto& s : target_sites())
      for (int k = 0; k < 3; ++k) d->site_xpos[3 * s.first + k] = s.second[k];
  }

  int hand_ = -1, right_ee_ = -1, left_ee_ = -1, mocap_ = -1;
  int64_t path_length_ = 0;
  int64_t num_resets_ = 0;
  bool constructed_ = false;
  bool sim_warning_ = false;
  std::string warning_text_;
  std::array<double, 18> prev_curr_{};
  std::array<double, 39> last_obs_{};
};

}  // namespace metaworld
}  // namespace forediff
