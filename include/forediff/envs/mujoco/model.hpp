// What every MuJoCo task of forediff shares (envs/metaworld/, envs/adroit/): a compiled scene owned as
// one mjModel and one mjData, lookups by name whose errors name the scene file, file checks that name
// what is missing, and stepping that turns MuJoCo warnings and non-finite states into a message instead
// of MuJoCo's default of printing and appending to MUJOCO_LOG.TXT.
#pragma once

#include <mujoco/mujoco.h>

#include <sys/stat.h>
#include <array>
#include <cmath>
#include <mutex>
#include <string>
#include <utility>

#include "forediff/core/error.hpp"

namespace forediff {
namespace mujoco {

using Vec3 = std::array<double, 3>;

namespace detail {
// MuJoCo's warnings go through one process-wide hook; it records the text per thread (MuJoCo calls it
// on the thread that steps). step_checked() clears it before each mj_step and takes it when read, so a
// message never outlives the step that raised it (MuJoCo calls the hook only on the first warning of a
// kind per mjData, and not at all for a state that turns non-finite without a warning).
inline std::string& last_mujoco_warning() {
  thread_local std::string text;
  return text;
}
inline std::string take_last_mujoco_warning() {
  std::string text = std::move(last_mujoco_warning());
  last_mujoco_warning().clear();
  return text;
}
inline void mujoco_warning_hook(const char* msg) { last_mujoco_warning() = msg ? msg : ""; }
inline void install_mujoco_hooks() {
  static std::once_flag once;
  std::call_once(once, [] { mju_user_warning = &mujoco_warning_hook; });
}
}  // namespace detail

inline bool is_dir(const std::string& p) {
  struct stat st;
  return ::stat(p.c_str(), &st) == 0 && S_ISDIR(st.st_mode);
}
inline bool is_file(const std::string& p) {
  struct stat st;
  return ::stat(p.c_str(), &st) == 0 && S_ISREG(st.st_mode);
}

// A compiled scene: one mjModel and one mjData, owned. Each environment owns its own (tasks edit model
// fields at reset, renderers edit cameras), so workers never share mutable MuJoCo state. `component`
// ("metaworld", "adroit") starts every error message.
class Scene {
 public:
  Scene(const std::string& path, const std::string& component) : path_(path), component_(component) {
    detail::install_mujoco_hooks();
    char err[1024] = {0};
    m_ = mj_loadXML(path_.c_str(), nullptr, err, sizeof(err));
    FOREDIFF_CHECK(m_ != nullptr, component_, ": MuJoCo could not load '", path_, "': ", err);
    d_ = mj_makeData(m_);
    if (!d_) {
      mj_deleteModel(m_);
      fail(component_, ": mj_makeData failed for '", path_, "'");
    }
  }
  ~Scene() {
    if (d_) mj_deleteData(d_);
    if (m_) mj_deleteModel(m_);
  }
  Scene(const Scene&) = delete;
  Scene& operator=(const Scene&) = delete;

  mjModel* model() const { return m_; }
  mjData* data() const { return d_; }
  const std::string& path() const { return path_; }

  int id(mjtObj type, const std::string& name) const {
    const int i = mj_name2id(m_, type, name.c_str());
    FOREDIFF_CHECK(i >= 0, component_, ": ", path_, " has no ", mju_type2Str(type), " named '", name, "'");
    return i;
  }
  int body(const std::string& n) const { return id(mjOBJ_BODY, n); }
  int site(const std::string& n) const { return id(mjOBJ_SITE, n); }
  int geom(const std::string& n) const { return id(mjOBJ_GEOM, n); }
  int joint(const std::string& n) const { return id(mjOBJ_JOINT, n); }
  int camera(const std::string& n) const { return id(mjOBJ_CAMERA, n); }
  int actuator(const std::string& n) const { return id(mjOBJ_ACTUATOR, n); }
  int qpos_of_joint(const std::string& n) const { return m_->jnt_qposadr[joint(n)]; }
  int dof_of_joint(const std::string& n) const { return m_->jnt_dofadr[joint(n)]; }
  // The first joint of a body (MetaWorld's objects carry an unnamed <freejoint/>).
  int body_joint(const std::string& n) const {
    const int b = body(n);
    FOREDIFF_CHECK(m_->body_jntnum[b] >= 1, component_, ": body '", n, "' in ", path_, " has no joint");
    return m_->body_jntadr[b];
  }

  Vec3 xpos(int body) const { return {d_->xpos[3 * body], d_->xpos[3 * body + 1], d_->xpos[3 * body + 2]}; }
  Vec3 site_xpos(int s) const {
    return {d_->site_xpos[3 * s], d_->site_xpos[3 * s + 1], d_->site_xpos[3 * s + 2]};
  }
  Vec3 geom_xpos(int g) const {
    return {d_->geom_xpos[3 * g], d_->geom_xpos[3 * g + 1], d_->geom_xpos[3 * g + 2]};
  }
  void set_body_pos(int body, const Vec3& p) const {
    for (int k = 0; k < 3; ++k) m_->body_pos[3 * body + k] = p[k];
  }

 private:
  std::string path_, component_;
  mjModel* m_ = nullptr;
  mjData* d_ = nullptr;
};

// `substeps` mj_step calls with the current ctrl. Returns "" when all went well, else what went wrong
// (MuJoCo's warning text, or a non-finite qpos) after the substep that raised it; warnings are read from
// mjData's per-warning counters, which are per-data and so thread-safe, and the text is only ever the one
// this substep raised.
inline std::string step_checked(const mjModel* m, mjData* d, int substeps) {
  for (int s = 0; s < substeps; ++s) {
    std::array<int, mjNWARNING> before;
    for (int w = 0; w < mjNWARNING; ++w) before[w] = d->warning[w].number;
    detail::last_mujoco_warning().clear();
    mj_step(m, d);
    int raised = -1;  // a warning kind this substep raised
    for (int w = 0; w < mjNWARNING && raised < 0; ++w)
      if (d->warning[w].number != before[w]) raised = w;
    bool finite = true;
    for (int i = 0; i < m->nq && finite; ++i) finite = std::isfinite(d->qpos[i]);
    if (raised >= 0 || !finite) {
      std::string what = detail::take_last_mujoco_warning();
      if (what.empty() && raised >= 0) what = mju_warningText(raised, d->warning[raised].lastinfo);
      if (!finite) return what.empty() ? std::string("non-finite qpos") : "non-finite qpos: " + what;
      return what.empty() ? std::string("MuJoCo warning") : what;
    }
  }
  return "";
}

}  // namespace mujoco
}  // namespace forediff
