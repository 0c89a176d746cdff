// The built-in manipulation tasks (reach, push, pick-place, pick-place-shelf, push-wall, stack,
// peg-insert) on the simulated tabletop of envs/scene.hpp: seeded random initial states, a scripted
// expert (a state machine on the true scene state) and a success rule per task. docs/tasks.md has more.
#pragma once

#include <algorithm>
#include <array>
#include <cmath>
#include <memory>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/core/rng.hpp"
#include "forediff/envs/env.hpp"
#include "forediff/envs/scene.hpp"

namespace forediff::envs {

// Common machinery of the built-in tasks: 4-D MetaWorld-style action, 9-D state, clouds rendered from
// a generator seeded by (seed, step) so an observation never depends on which earlier steps rendered.
class SimTask : public Env {
 public:
  SimTask(std::string name, int64_t max_steps, const EnvOptions& options)
      : name_(std::move(name)), max_steps_(max_steps), options_(options) {}

  std::string name() const override { return name_; }
  int64_t action_dim() const override { return 4; }
  int64_t state_dim() const override { return 9; }
  int64_t num_points() const override { return options_.num_points; }
  int64_t max_episode_steps() const override { return max_steps_; }
  void set_render_cloud(bool on) override { render_ = on; }

  EnvObservation reset(uint64_t seed) override {
    seed_ = seed;
    steps_ = 0;
    phase_ = 0;
    scene_ = Scene{};
    Generator gen(seed * 0x9E3779B97F4A7C15ull + 0x5851F42D4C957F2Dull);
    scene_.gripper.tcp =
        Vec3(uniform(gen, -0.05, 0.05), uniform(gen, -0.22, -0.18), uniform(gen, 0.12, 0.18));
    build(gen);
    return observe();
  }

  EnvStep step(const std::vector<float>& action) override {
    FOREDIFF_CHECK(action.size() == 4, name_, ": step: action must have 4 values (dx, dy, dz, gripper), got ",
                   action.size());
    scene_.step({double(action[0]), double(action[1]), double(action[2]), double(action[3])});
    ++steps_;
    EnvStep r;
    r.info.step = steps_;
    r.info.success = success();
    r.reward = r.info.success ? 1.0 : 0.0;
    r.done = r.info.success || steps_ >= max_steps_;
    r.observation = observe();
    return r;
  }

  // The expert advances its state machine on each call: call it once per step.
  std::optional<std::vector<float>> expert_action() override {
    const std::array<double, 4> a = expert();
    return std::vector<float>{float(a[0]), float(a[1]), float(a[2]), float(a[3])};
  }

  // The task's success rule on the current scene.
  virtual bool success() const = 0;

  // The scene, for inspection and for building hand-made states (tests, pictures).
  const Scene& scene() const { return scene_; }
  Scene& mutable_scene() { return scene_; }
  int64_t steps() const { return steps_; }

 protected:
  virtual void build(Generator& gen) = 0;
  virtual std::array<double, 4> expert() = 0;

  static double uniform(Generator& g, double lo, double hi) { return lo + (hi - lo) * g.uniform_double(); }

  EnvObservation observe() const {
    EnvObservation o;
    const auto s = scene_.state();
    o.state = Tensor<float>::from_vector({9}, std::vector<float>(s.begin(), s.end()));
    if (options_.num_points > 0 && render_) {
      Generator g(seed_ * 0xD1B54A32D192ED03ull + uint64_t(steps_) * 0x9E3779B97F4A7C15ull + 1);
      o.point_cloud = scene_.point_cloud(options_.num_points, options_.noise_std, g);
    }
    return o;
  }

  // Action that moves the tcp straight toward target (at most 1 cm per step on each axis).
  std::array<double, 4> move_to(const Vec3& target, double grip) const {
    Vec3 v = (target - scene_.gripper.tcp) * (1.0 / GripperSpec::kActionScale);
    const double m = v.max_abs();
    if (m > 1) v = v * (1.0 / m);
    return {v.x, v.y, v.z, grip};
  }
  bool near(const Vec3& target, double tol = 0.002) const {
    return (target - scene_.gripper.tcp).max_abs() < tol;
  }
  const Solid& obj(int i) const { return scene_.objects[size_t(i)].solid; }
  Marker flat_marker(double x, double y, double z) const {
    return Marker{Solid::cylinder(Vec3(x, y, z + 0.001), 0.02, 0.001), Rgb{40, 200, 60}};
  }

  // Pick object i, carry it at tcp height carry_z and release it with its centre at `place`.
  // Uses phases [base, base + 8); returns nullopt once finished.
  std::optional<std::array<double, 4>> pick_and_place(int base, int i, const Vec3& place, double carry_z,
                                                      double grasp_dz) {
    const Gripper& g = scene_.gripper;
    const Vec3 c = obj(i).center;
    for (int guard = 0; guard < 8; ++guard) {
      const int p = phase_ - base;
      if (p == 0) {
        const Vec3 t(c.x, c.y, carry_z);
        if (!near(t)) return move_to(t, -1);
      } else if (p == 1) {
        const Vec3 t(c.x, c.y, c.z + grasp_dz);
        if (!near(t)) return move_to(t, -1);
      } else if (p == 2) {
        if (g.held != i) return std::array<double, 4>{0, 0, 0, 1};
      } else if (p == 3) {
        const Vec3 t(g.tcp.x, g.tcp.y, carry_z);
        if (!near(t)) return move_to(t, 1);
      } else if (p == 4) {
        const Vec3 t(place.x + g.tcp.x - c.x, place.y + g.tcp.y - c.y, carry_z);
        if (!near(t, 0.001)) return move_to(t, 1);
      } else if (p == 5) {
        const Vec3 t = place + (g.tcp - c);
        if (!near(t, 0.001)) return move_to(t, 1);
      } else if (p == 6) {
        if (g.held == i || g.width < 2 * obj(i).half_y() + 0.02) return std::array<double, 4>{0, 0, 0, -1};
      } else if (p == 7) {
        return move_to(Vec3(g.tcp.x, g.tcp.y, carry_z), -1);
      } else {
        return std::nullopt;
      }
      ++phase_;
    }
    return std::array<double, 4>{0, 0, 0, -1};
  }

  // Push object i in the table plane until its centre is at target (xy). Lifts to z_safe, moves
  // behind the object (opposite the target), lowers the closed gripper to the table and pushes.
  // Uses phases [base, base + 4); returns nullopt once finished.
  std::optional<std::array<double, 4>> push_to(int base, int i, double tx, double ty, double z_safe) {
    const Gripper& g = scene_.gripper;
    const Vec3 c = obj(i).center;
    for (int guard = 0; guard < 4; ++guard) {
      const int p = phase_ - base;
      if (p == 0) {
        const double dx = tx - c.x, dy = ty - c.y, d = std::hypot(dx, dy);
        pre_ = Vec3(c.x - dx / std::max(d, 1e-9) * 0.06, c.y - dy / std::max(d, 1e-9) * 0.06, 0);
        const Vec3 t(g.tcp.x, g.tcp.y, z_safe);
        if (!near(t) && !near(Vec3(pre_.x, pre_.y, g.tcp.z), 0.004)) return move_to(t, 1);
      } else if (p == 1) {
        const Vec3 t(pre_.x, pre_.y, std::max(z_safe, g.tcp.z));
        if (!near(Vec3(pre_.x, pre_.y, g.tcp.z), 0.002)) return move_to(t, 1);
      } else if (p == 2) {
        const Vec3 t(pre_.x, pre_.y, scene_.hand_low.z);
        if (!near(t)) return move_to(t, 1);
      } else if (p == 3) {
        Vec3 v((tx - c.x) / GripperSpec::kActionScale, (ty - c.y) / GripperSpec::kActionScale, 0);
        if (v.max_abs() * GripperSpec::kActionScale < 0.002) {
          ++phase_;
          return std::nullopt;
        }
        if (v.max_abs() > 1) v = v * (1.0 / v.max_abs());
        return std::array<double, 4>{v.x, v.y, (scene_.hand_low.z - g.tcp.z) / GripperSpec::kActionScale, 1};
      } else {
        return std::nullopt;
      }
      ++phase_;
    }
    return std::array<double, 4>{0, 0, 0, 1};
  }

  Scene scene_;
  std::string name_;
  int64_t max_steps_;
  EnvOptions options_;
  bool render_ = true;
  uint64_t seed_ = 0;
  int64_t steps_ = 0;
  int phase_ = 0;  // the expert's state
  Vec3 pre_;       // push_to's approach point
};

// Easy. Move the tcp to a goal point in the air (a green cube in the cloud).
// Success: tcp within 2 cm of the goal.
class ReachTask : public SimTask {
 public:
  explicit ReachTask(const EnvOptions& o) : SimTask("reach", 100, o) {}
  bool success() const override { return (scene_.gripper.tcp - goal_).norm() < 0.02; }
  Vec3 goal() const { return goal_; }

 protected:
  void build(Generator& gen) override {
    goal_ = Vec3(uniform(gen, -0.2, 0.2), uniform(gen, -0.1, 0.22), uniform(gen, 0.05, 0.3));
    scene_.markers.push_back(Marker{Solid::box(goal_, Vec3(0.01, 0.01, 0.01)), Rgb{40, 200, 60}});
  }
  std::array<double, 4> expert() override { return move_to(goal_, -1); }
  Vec3 goal_;
};

// Easy. Push a 4 cm block across the table onto a goal disc.
// Success: block centre within 3 cm of the goal (in the table plane), block on the table.
class PushTask : public SimTask {
 public:
  explicit PushTask(const EnvOptions& o) : SimTask("push", 150, o) {}
  bool success() const override {
    const Solid& b = obj(0);
    return std::hypot(b.center.x - goal_.x, b.center.y - goal_.y) < 0.03 && b.zmin() < 1e-3;
  }
  Vec3 goal() const { return goal_; }

 protected:
  void build(Generator& gen) override {
    scene_.objects.push_back(Object{Solid::box(
        Vec3(uniform(gen, -0.12, 0.12), uniform(gen, -0.12, -0.04), 0.02), Vec3(0.02, 0.02, 0.02))});
    goal_ = Vec3(uniform(gen, -0.15, 0.15), uniform(gen, 0.05, 0.18), 0);
    scene_.markers.push_back(flat_marker(goal_.x, goal_.y, 0));
  }
  std::array<double, 4> expert() override {
    if (auto a = push_to(0, 0, goal_.x, goal_.y, 0.08)) return *a;
    return {0, 0, 0, 1};
  }
  Vec3 goal_;
};

// Medium. Pick up a 4 cm block and put it down on a goal disc on the table.
// Success: block within 3 cm of the goal, resting on the table, released.
class PickPlaceTask : public SimTask {
 public:
  explicit PickPlaceTask(const EnvOptions& o) : SimTask("pick-place", 150, o) {}
  bool success() const override {
    const Solid& b = obj(0);
    return std::hypot(b.center.x - goal_.x, b.center.y - goal_.y) < 0.03 && scene_.resting(0) &&
           b.zmin() < 1e-3;
  }
  Vec3 goal() const { return goal_; }

 protected:
  void build(Generator& gen) override {
    scene_.objects.push_back(Object{Solid::box(
        Vec3(uniform(gen, -0.12, 0.12), uniform(gen, -0.12, -0.02), 0.02), Vec3(0.02, 0.02, 0.02))});
    goal_ = Vec3(uniform(gen, -0.15, 0.15), uniform(gen, 0.06, 0.2), 0);
    scene_.markers.push_back(flat_marker(goal_.x, goal_.y, 0));
  }
  std::array<double, 4> expert() override {
    if (auto a = pick_and_place(0, 0, Vec3(goal_.x, goal_.y, 0.024), 0.12, 0.0)) return *a;
    return {0, 0, 0, -1};
  }
  Vec3 goal_;
};

// Hard (two stages with a raised target). Pick up a block and place it on a goal disc on a shelf board
// 12 cm above the table, carrying it over the board's front edge.
// Success: block within 3 cm of the goal, resting on the shelf board, released.
class PickPlaceShelfTask : public SimTask {
 public:
  static constexpr double kShelfTop = 0.12;
  explicit PickPlaceShelfTask(const EnvOptions& o) : SimTask("pick-place-shelf", 200, o) {}
  bool success() const override {
    const Solid& b = obj(0);
    return std::hypot(b.center.x - goal_.x, b.center.y - goal_.y) < 0.03 && scene_.resting(0) &&
           std::abs(b.zmin() - kShelfTop) < 1e-3;
  }
  Vec3 goal() const { return goal_; }

 protected:
  void build(Generator& gen) override {
    const double sx = uniform(gen, -0.1, 0.1), sy = 0.2;
    const Rgb wood{170, 120, 70};
    scene_.statics.push_back(
        StaticBody{Solid::box(Vec3(sx, sy, kShelfTop - 0.01), Vec3(0.1, 0.06, 0.01)), wood});
    for (double side : {-1.0, 1.0})
      scene_.statics.push_back(
          StaticBody{Solid::box(Vec3(sx + side * 0.09, sy, 0.05), Vec3(0.01, 0.05, 0.05)), Rgb{140, 95, 55}});
    scene_.objects.push_back(Object{Solid::box(
        Vec3(uniform(gen, -0.12, 0.12), uniform(gen, -0.12, -0.04), 0.02), Vec3(0.02, 0.02, 0.02))});
    goal_ = Vec3(sx + uniform(gen, -0.05, 0.05), sy + uniform(gen, -0.02, 0.02), kShelfTop);
    scene_.markers.push_back(flat_marker(goal_.x, goal_.y, kShelfTop));
  }
  std::array<double, 4> expert() override {
    if (auto a = pick_and_place(0, 0, Vec3(goal_.x, goal_.y, kShelfTop + 0.024), 0.2, 0.0)) return *a;
    return {0, 0, 0, -1};
  }
  Vec3 goal_;
};

// Hard (three pushes). Push a block to a goal behind a 6 cm high wall: sideways past the wall's end,
// forward beyond it, then back sideways onto the goal.
// Success: block within 3 cm of the goal, on the table.
class PushWallTask : public SimTask {
 public:
  explicit PushWallTask(const EnvOptions& o) : SimTask("push-wall", 200, o) {}
  bool success() const override {
    const Solid& b = obj(0);
    return std::hypot(b.center.x - goal_.x, b.center.y - goal_.y) < 0.03 && b.zmin() < 1e-3;
  }
  Vec3 goal() const { return goal_; }

 protected:
  void build(Generator& gen) override {
    const double wx = uniform(gen, -0.05, 0.05);
    scene_.statics.push_back(
        StaticBody{Solid::box(Vec3(wx, 0, 0.03), Vec3(0.07, 0.01, 0.03)), Rgb{150, 150, 160}});
    scene_.objects.push_back(Object{Solid::box(
        Vec3(wx + uniform(gen, -0.03, 0.03), uniform(gen, -0.16, -0.1), 0.02), Vec3(0.02, 0.02, 0.02))});
    goal_ = Vec3(wx + uniform(gen, -0.03, 0.03), uniform(gen, 0.1, 0.16), 0);
    scene_.markers.push_back(flat_marker(goal_.x, goal_.y, 0));
    const double ex = wx <= 0 ? wx + 0.1 : wx - 0.1;  // past the wall's end with room for the block
    waypoints_ = {{ex, obj(0).center.y}, {ex, goal_.y}, {goal_.x, goal_.y}};
  }
  std::array<double, 4> expert() override {
    for (size_t k = 0; k < waypoints_.size(); ++k) {
      const int base = int(k) * 4;
      if (phase_ < base + 4) {
        if (auto a = push_to(base, 0, waypoints_[k][0], waypoints_[k][1], 0.1)) return *a;
      }
    }
    return {0, 0, 0, 1};
  }
  Vec3 goal_;
  std::vector<std::array<double, 2>> waypoints_;
};

// Hard (precise placement on a movable base). Pick a red 4 cm block and stack it on a blue 5 cm block.
// Success: red block resting on the blue block's top, centres within 2 cm, released.
class StackTask : public SimTask {
 public:
  explicit StackTask(const EnvOptions& o) : SimTask("stack", 200, o) {}
  bool success() const override {
    const Solid& a = obj(0);
    const Solid& b = obj(1);
    return std::hypot(a.center.x - b.center.x, a.center.y - b.center.y) < 0.02 && scene_.resting(0) &&
           std::abs(a.zmin() - b.zmax()) < 1e-3;
  }

 protected:
  void build(Generator& gen) override {
    scene_.objects.push_back(Object{Solid::box(
        Vec3(uniform(gen, -0.12, 0.12), uniform(gen, -0.12, -0.04), 0.02), Vec3(0.02, 0.02, 0.02))});
    scene_.objects.push_back(
        Object{Solid::box(Vec3(uniform(gen, -0.15, 0.15), uniform(gen, 0.05, 0.18), 0.025),
                          Vec3(0.025, 0.025, 0.025)),
               Rgb{40, 80, 220}});
  }
  std::array<double, 4> expert() override {
    const Solid& b = obj(1);
    if (auto a = pick_and_place(0, 0, Vec3(b.center.x, b.center.y, b.zmax() + 0.024), 0.14, 0.0)) return *a;
    return {0, 0, 0, -1};
  }
};

// Hard (insertion with 7 mm clearance). Pick an 8 cm peg (cylinder, radius 1.5 cm) and insert it into
// the square hole (4.4 cm wide) of a 3 cm high frame.
// Success: peg bottom within 1 cm of the table and its axis within 1 cm of the hole's centre.
class PegInsertTask : public SimTask {
 public:
  explicit PegInsertTask(const EnvOptions& o) : SimTask("peg-insert", 200, o) {}
  bool success() const override {
    const Solid& p = obj(0);
    return p.zmin() < 0.01 && std::hypot(p.center.x - hole_.x, p.center.y - hole_.y) < 0.01;
  }
  Vec3 hole() const { return hole_; }

 protected:
  static constexpr double kInner = 0.022, kOuter = 0.06, kHeight = 0.03;
  void build(Generator& gen) override {
    hole_ = Vec3(uniform(gen, -0.12, 0.12), uniform(gen, 0.08, 0.16), 0);
    const double side = (kOuter - kInner) / 2, mid = (kOuter + kInner) / 2, hz = kHeight / 2;
    const Rgb grey{110, 110, 120};
    for (double s : {-1.0, 1.0}) {
      scene_.statics.push_back(
          StaticBody{Solid::box(Vec3(hole_.x + s * mid, hole_.y, hz), Vec3(side, kOuter, hz)), grey});
      scene_.statics.push_back(
          StaticBody{Solid::box(Vec3(hole_.x, hole_.y + s * mid, hz), Vec3(kInner, side, hz)), grey});
    }
    scene_.objects.push_back(Object{
        Solid::cylinder(Vec3(uniform(gen, -0.12, 0.12), uniform(gen, -0.12, -0.04), 0.04), 0.015, 0.04),
        Rgb{240, 150, 30}});
  }
  std::array<double, 4> expert() override {
    if (auto a = pick_and_place(0, 0, Vec3(hole_.x, hole_.y, 0.041), 0.14, 0.02)) return *a;
    return {0, 0, 0, -1};
  }
  Vec3 hole_;
};

namespace detail {
template <class Task>
EnvEntry builtin_entry(std::string tier, std::string description) {
  return EnvEntry{[](const EnvOptions& o) -> std::unique_ptr<Env> { return std::make_unique<Task>(o); },
                  std::move(tier), std::move(description), std::nullopt, std::nullopt};
}
}  // namespace detail

// The built-in suite for the registry (envs/registry.hpp), in difficulty order.
inline std::vector<std::pair<std::string, EnvEntry>> builtin_env_entries() {
  using detail::builtin_entry;
  return {
      {"reach", builtin_entry<ReachTask>("easy", "move the gripper to a goal point in the air")},
      {"push", builtin_entry<PushTask>("easy", "push a block onto a goal disc")},
      {"pick-place", builtin_entry<PickPlaceTask>("medium", "pick a block and place it on a goal disc")},
      {"pick-place-shelf", builtin_entry<PickPlaceShelfTask>("hard", "pick a block and place it on a shelf")},
      {"push-wall", builtin_entry<PushWallTask>("hard", "push a block around a wall onto a goal")},
      {"stack", builtin_entry<StackTask>("hard", "stack a block on another block")},
      {"peg-insert", builtin_entry<PegInsertTask>("hard", "pick a peg and insert it into a hole")}};
}

}  // namespace forediff::envs
